# @package _global_
# Table III: the cross-correlation search radii (short-term), everything else as Table I.
#   df3-train -m experiment=ablation_radius stage.segmenter_ckpt=<stage-1 ckpt> \
#       'fusion.radii=[1],[1,2],[1,2,4],[1,2,4,8],[1,2,4,8,16]'
#   df3-report outputs/forecasting/multiruns/<date>
defaults:
  - paper_table1
  - override /stage: forecasting
  - override /fusion: warp_xcorr

data:
  val_sets: [eval_short]
