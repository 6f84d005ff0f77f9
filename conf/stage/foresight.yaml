# @package _global_
# The DINO-Foresight-style baseline in the same pipeline (df3.baselines.foresight_module): PCA fitted on the
# first pca_batches training batches, predictor (smooth-L1 on PCA features) and DPT head (cross-entropy on the
# true target features) trained together; validation writes oracle / copy-last / foresight rows through the
# DPT head. The fusion group is not used.
defaults:
  - override /model: foresight

stage:
  name: foresight
  epochs: ${schedule.forecasting.epochs}
  val_every: ${schedule.forecasting.val_every}
  module: df3.baselines.foresight_module.ForesightModule
  monitor: val/short/foresight/miou
  pca_batches: 8
  dpt:                      # DPTHead kwargs (the paper: features 256, out_channels 128, 256, 512, 512)
    features: 256
    out_channels: [128, 256, 512, 512]
  optim:
    lr: ${schedule.forecasting.lr}
    weight_decay: 0.05
    warmup: 0.05
data:
  train_mode: forecasting
  val_sets: [eval_short, eval_mid]
