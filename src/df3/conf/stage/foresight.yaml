# @package _global_
# The DINO-Foresight-style baseline, step 2 of 2 (df3.lit.foresight.ForesightModule): the predictor learns in step
# 1's PCA, whose frozen DPT head reads out the oracle / copy-last / foresight rows. Pass model=foresight with it
# (the stage group does not choose the model group); the fusion group is not used.
defaults:
  - foresight_schema   # the keys and types of this stage (df3.utils.schemas): a misspelt key fails at composition
  - _self_

stage:
  name: foresight
  epochs: ${schedule.forecasting.epochs}
  val_every: ${schedule.forecasting.val_every}
  train_mode: forecasting          # what the training loader yields (data.train_mode reads it)
  val_sets: [eval_short, eval_mid]   # the validation loaders, in this order (data.val_sets reads it)
  monitor: val/short/foresight/feature_cos
  head_ckpt: null           # a stage=foresight_head checkpoint (its PCA and DPT head); null: feature cosine only
  pca_batches: 8            # without head_ckpt only: the PCA is fitted on this many training batches
  # the LightningModule, built by df3.lit.build with its parts: the predictor (model=foresight), step 1's frozen head;
  # the optimiser and scheduler arrive as partials
  module:
    _target_: df3.lit.foresight.ForesightModule
    pca_batches: ${stage.pca_batches}
    optimizer:
      _target_: torch.optim.AdamW
      _partial_: true
      lr: ${schedule.forecasting.lr}
      weight_decay: 0.05
    scheduler:
      _target_: df3.lit.common.warmup_cosine
      _partial_: true
      warmup: 0.05           # a share of all steps, or a step count
