# @package _global_
# Table II: the context-fusion ablation (short-term mIoU / MO-mIoU), everything else as Table I. Three sweeps into
# one folder; df3-report puts their rows in one table (columns fusion mode, f_T shortcut, λ_nce):
#   S="stage.segmenter_ckpt=<stage-1 ckpt>"; D=outputs/table2
#   df3-train -m experiment=ablation_fusion $S fusion=concat,attn,warp,xcorr,warp_xcorr hydra.sweep.dir=$D/fusion
#   df3-train -m experiment=ablation_fusion $S fusion=warp_xcorr loss.lambda_nce=0 hydra.sweep.dir=$D/no_nce
#   df3-train -m experiment=ablation_fusion $S fusion=concat,attn,warp,xcorr,warp_xcorr fusion.shortcut=false \
#       hydra.sweep.dir=$D/no_shortcut        # the variants as the paper's equations state them (no f_T shortcut)
#   df3-report $D
defaults:
  - paper_table1
  - override /stage: forecasting

data:
  val_sets: [eval_short]
