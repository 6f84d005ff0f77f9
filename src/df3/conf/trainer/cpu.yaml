_target_: lightning.Trainer
accelerator: cpu
devices: 1
num_nodes: 1              # machines; under SLURM, hydra/launcher=slurm asks for this many nodes (conf/hydra/launcher/slurm.yaml)
max_epochs: ${stage.epochs}
max_steps: -1
fast_dev_run: false        # true (or N): one (N) train and val batch through everything, no checkpoints; trainer=debug
precision: 32-true
gradient_clip_val: 1.0
log_every_n_steps: 10
check_val_every_n_epoch: ${stage.val_every}
num_sanity_val_steps: 0
deterministic: false
enable_model_summary: false
enable_progress_bar: true   # false also drops callbacks.progress_bar (df3.cli.runner.build_trainer)
default_root_dir: ${paths.output_dir}
