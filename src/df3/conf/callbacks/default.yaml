model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: best
  monitor: ${stage.monitor}
  mode: max
  save_last: true
  save_top_k: 1
  auto_insert_metric_name: false
progress_bar:
  _target_: lightning.pytorch.callbacks.RichProgressBar
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
float32_matmul_precision:   # on a CUDA device: high = TF32 tensor-core matmuls, highest = full float32; nothing on a CPU
  _target_: df3.lit.callbacks.Float32MatmulPrecision
  precision: high
