# @package _global_
# Stage 1: task queries + heads on true L1 features of annotated frames.
defaults:
  - segmentation_schema   # the keys and types of this stage (df3.utils.schemas): a misspelt key fails at composition
  - _self_

stage:
  name: segmentation
  epochs: ${schedule.segmentation.epochs}
  val_every: ${schedule.segmentation.val_every}  # epochs between validations
  train_mode: segmentation          # what the training loader yields (data.train_mode reads it)
  val_sets: [segmentation]   # the validation loaders, in this order (data.val_sets reads it)
  monitor: val/miou
  feature_cache: false      # true needs data.augment=false: L1 features computed once, reused every epoch
  export: null              # also write a slim stage-1 checkpoint here at the end (what stage.segmenter_ckpt reads)
  # the LightningModule, built by df3.lit.build with its part: the segmenter (segmenter group) on the frozen backbone;
  # the optimiser and scheduler arrive as partials
  module:
    _target_: df3.lit.segmentation.SegmentationModule
    feature_cache: ${stage.feature_cache}
    export: ${stage.export}
    optimizer:
      _target_: torch.optim.AdamW
      _partial_: true
      lr: ${schedule.segmentation.lr}
      weight_decay: 0.05
    scheduler:
      _target_: df3.lit.common.warmup_cosine
      _partial_: true
      warmup: 0.05           # a share of all steps, or a step count
