# @package _global_
# Stage 2: prediction queries + context fusion, feature loss; validation through a frozen stage-1 segmenter.
defaults:
  - forecasting_schema   # the keys and types of this stage (df3.utils.schemas): a misspelt key fails at composition
  - _self_

stage:
  name: forecasting
  epochs: ${schedule.forecasting.epochs}
  val_every: ${schedule.forecasting.val_every}  # epochs between validations
  train_mode: forecasting          # what the training loader yields (data.train_mode reads it)
  val_sets: [eval_short, eval_mid]   # the validation loaders, in this order (data.val_sets reads it)
  monitor: val/short/df3/feature_cos
  segmenter_ckpt: null      # a stage-1 checkpoint; without it only feature cosine is reported
  readout_ckpt: null        # a stage=readout checkpoint: depth and normal rows too (needs data.targets to load them)
  init_from: null           # a stage-2 checkpoint to fine-tune (e.g. a Cityscapes forecaster on your own videos): its
                            # forecaster's weights only (prediction queries, fusion), on the same backbone, of this
                            # run's shape (model, fusion, window). Fine-tuning, not resuming: the optimiser, step
                            # counter and LR schedule start fresh; the backbone is this run's and stage.segmenter_ckpt
                            # picks the read-out (resuming a run is ckpt_path=)
  feature_cache: false
  context_cache: false     # true (needs feature_cache and model.context_attention=frame): each context frame's
                            # keys/values at every terminal block computed once too (df3.lit.common.ContextCache)
  # the LightningModule, built by df3.lit.build with its parts: the forecaster (model + fusion), the loss and
  # the frozen stage-1 segmenter; the optimiser and scheduler arrive as partials
  module:
    _target_: df3.lit.forecasting.ForecastingModule
    feature_cache: ${stage.feature_cache}
    context_cache: ${stage.context_cache}
    optimizer:
      _target_: torch.optim.AdamW
      _partial_: true
      lr: ${schedule.forecasting.lr}
      weight_decay: 0.05
    scheduler:
      _target_: df3.lit.common.warmup_cosine
      _partial_: true
      warmup: 0.05           # a share of all steps, or a step count
