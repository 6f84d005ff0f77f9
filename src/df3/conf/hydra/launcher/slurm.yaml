# SLURM through Hydra's submitit plugin: every job of a multirun becomes one task of a SLURM array job, one srun task
# per GPU; a time limit is met by Lightning's requeue (docs/cluster.md), e.g.
#   df3-train -m experiment=ablation_fusion fusion=concat,attn,warp,xcorr,warp_xcorr \
#       hydra/launcher=slurm hydra.launcher.partition=gpu trainer=gpu
#   df3-train hydra/launcher=slurm -m trainer=ddp trainer.devices=4 trainer.num_nodes=2 ...   # DDP over 2 nodes
defaults:
  - submitit_slurm

partition: null                  # hydra.launcher.partition=<your GPU partition>
account: null
qos: null
constraint: null                 # e.g. a100|h100
# GPUs and tasks per node and nodes are trainer.devices and trainer.num_nodes: set those, not these. One launcher
# serves the whole multirun, so they may be overridden but not swept.
gpus_per_node: ${trainer.devices}
tasks_per_node: ${trainer.devices}
nodes: ${trainer.num_nodes}
cpus_per_task: 8                 # data-loader workers per GPU + 1 (data.num_workers)
mem_gb: null                     # null = the partition's default
timeout_min: 1440                # per job (SLURM --time); a longer run is requeued (signal_delay_s)
signal_delay_s: 120              # SIGUSR1 this long before the time limit: Lightning saves hpc_ckpt_<n>.ckpt, requeues
max_num_timeout: 0               # submitit's own requeue off (it would listen to USR2, which is not sent)
additional_parameters:
  signal: USR1@${hydra.launcher.signal_delay_s}
setup: null                      # shell lines before srun, e.g. ["module load cuda", "source .venv/bin/activate"]
