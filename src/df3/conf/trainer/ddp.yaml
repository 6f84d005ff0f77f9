# Data-parallel on every visible device (NCCL on GPUs, gloo on CPUs): trainer=ddp trainer.devices=4; across
# machines add trainer.num_nodes=N (under SLURM: hydra/launcher=slurm, which reads both; docs/cluster.md).
defaults:
  - cpu
accelerator: auto
devices: 2
strategy: ddp
