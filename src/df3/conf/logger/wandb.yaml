# Offline unless you turn it on: logger=wandb logger.wandb.offline=false logger.wandb.project=<yours>
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  save_dir: ${paths.output_dir}
  project: df3
  offline: true
  log_model: false
