# Data-parallel on every visible device (NCCL on GPUs, gloo on CPUs): trainer=ddp trainer.devices=4
# Across machines: trainer.num_nodes=N, e.g. under SLURM
#   df3-train -m hydra/launcher=slurm trainer=ddp trainer.devices=4 trainer.num_nodes=2 ...
# Lightning detects the SLURM environment (ranks, master address) itself; the launcher's tasks per node and
# nodes are these devices and num_nodes (conf/hydra/launcher/slurm.yaml), so they cannot disagree.
defaults:
  - cpu
accelerator: auto
devices: 2
strategy: ddp
