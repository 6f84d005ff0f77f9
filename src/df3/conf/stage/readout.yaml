# @package _global_
# Depth and normals: per-patch linear heads after the frozen terminal blocks, on true L1 features of labelled frames
# (what stage 1 is for segmentation; df3.lit.readout.ReadoutModule).
defaults:
  - readout_schema   # the keys and types of this stage (df3.utils.schemas): a misspelt key fails at composition
  - _self_

stage:
  name: readout
  epochs: ${schedule.readout.epochs}
  val_every: ${schedule.readout.val_every}  # epochs between validations
  train_mode: segmentation          # single labelled frames (data.train_mode reads it)
  val_sets: [segmentation]          # the annotated val frames
  monitor: val/depth_abs_rel
  feature_cache: false      # true needs data.augment=false: L1 features computed once, reused every epoch
  export: null              # also write a slim read-out checkpoint here at the end (what stage.readout_ckpt reads)
  module:
    _target_: df3.lit.readout.ReadoutModule
    feature_cache: ${stage.feature_cache}
    export: ${stage.export}
    optimizer:
      _target_: torch.optim.AdamW
      _partial_: true
      lr: ${schedule.readout.lr}
      weight_decay: 0.05
    scheduler:
      _target_: df3.lit.common.warmup_cosine
      _partial_: true
      warmup: 0.05
data:
  targets: ${readout.tasks}   # the labelled frames' depth and normals (df3.data.depth_normals)
