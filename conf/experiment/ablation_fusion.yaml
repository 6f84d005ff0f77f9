# @package _global_
# Table II: the context-fusion ablation (short-term mIoU / MO-mIoU), everything else as Table I.
#   df3-train -m experiment=ablation_fusion stage.segmenter_ckpt=<stage-1 ckpt> \
#       fusion=concat,attn,warp,xcorr,warp_xcorr
#   df3-report outputs/forecasting/multiruns/<date>
defaults:
  - paper_table1
  - override /stage: forecasting

data:
  val_sets: [eval_short]
