# @package _global_
# The DINO-Foresight-style baseline, step 1 of 2 (df3.lit.foresight.ForesightHeadModule): the PCA of the multi-layer
# features and the DPT head on the true features of annotated frames; its checkpoint is stage=foresight's
# stage.head_ckpt (same model.layers and model.pca_dim). Pass model=foresight with it.
defaults:
  - foresight_head_schema   # the keys and types of this stage (df3.utils.schemas): a misspelt key fails at composition
  - _self_

stage:
  name: foresight_head
  epochs: ${schedule.segmentation.epochs}
  val_every: ${schedule.segmentation.val_every}
  train_mode: segmentation          # what the training loader yields (data.train_mode reads it)
  val_sets: [segmentation]   # the validation loaders, in this order (data.val_sets reads it)
  monitor: val/miou
  pca_batches: 8            # the PCA is fitted on this many training batches
  dpt:                      # DPTHead kwargs (the paper: features 256, out_channels 128, 256, 512, 512)
    features: 256
    out_channels: [128, 256, 512, 512]
  dense_tasks: []           # depth, normals: one more DPT head each (DINO-Foresight's), trained with segmentation's
  # the LightningModule, built by df3.lit.build with its parts: the backbone, model.layers and model.pca_dim's PCA;
  # the optimiser and scheduler arrive as partials
  module:
    _target_: df3.lit.foresight.ForesightHeadModule
    pca_batches: ${stage.pca_batches}
    dpt: ${stage.dpt}
    dense_tasks: ${stage.dense_tasks}
    optimizer:
      _target_: torch.optim.AdamW
      _partial_: true
      lr: ${schedule.segmentation.lr}
      weight_decay: 0.05
    scheduler:
      _target_: df3.lit.common.warmup_cosine
      _partial_: true
      warmup: 0.05           # a share of all steps, or a step count
data:
  targets: ${stage.dense_tasks}   # the annotated frames' depth and normals (df3.data.depth_normals)
