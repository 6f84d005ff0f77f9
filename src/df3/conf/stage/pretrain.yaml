# @package _global_
# Stage 0 (embedded default only): pretrain the small ViT on single frames of the synthetic world.
defaults:
  - pretrain_schema   # the keys and types of this stage (df3.utils.schemas): a misspelt key fails at composition
  - _self_

stage:
  name: pretrain
  epochs: ${schedule.pretrain.epochs}
  val_every: ${schedule.pretrain.val_every}  # epochs between validations
  train_mode: segmentation          # what the training loader yields (data.train_mode reads it)
  val_sets: [segmentation]   # the validation loaders, in this order (data.val_sets reads it)
  monitor: val/miou
  objective: masked_segmentation
  mask_ratio: [0.0, 0.6]     # share of patch tokens replaced by a mask token, drawn per batch
  aux_weight: 0.5            # weight of the linear read-out of L1 (block context_layer) features
  init_values: 0.1           # layer-scale init for training from scratch (architecture unchanged)
  export: null               # write the timm-format backbone here (.safetensors) at the end
  feature_cache: false
  # the LightningModule, built by df3.lit.build with its part: the timm ViT of the backbone group, from random init;
  # the optimiser and scheduler arrive as partials
  module:
    _target_: df3.lit.pretrain.PretrainModule
    context_layer: ${backbone.context_layer}   # L1: the block the aux read-out reads
    mask_ratio: ${stage.mask_ratio}
    aux_weight: ${stage.aux_weight}
    export: ${stage.export}
    optimizer:
      _target_: torch.optim.AdamW
      _partial_: true
      lr: ${schedule.pretrain.lr}
      weight_decay: 0.05
    scheduler:
      _target_: df3.lit.common.warmup_cosine
      _partial_: true
      warmup: 0.05           # a share of all steps, or a step count
