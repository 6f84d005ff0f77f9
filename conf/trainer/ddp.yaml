# Data-parallel on every visible device (NCCL on GPUs, gloo on CPUs): trainer=ddp trainer.devices=4
defaults:
  - cpu
accelerator: auto
devices: 2
strategy: ddp
