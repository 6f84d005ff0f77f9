# SLURM through Hydra's submitit plugin (hydra-submitit-launcher): every job of a sweep becomes one task of a
# SLURM array job, e.g.
#   df3-train -m experiment=ablation_fusion fusion=concat,attn,warp,xcorr,warp_xcorr \
#       hydra/launcher=slurm hydra.launcher.partition=gpu trainer=gpu
#   df3-train hydra/launcher=slurm -m trainer=ddp trainer.devices=4 trainer.num_nodes=2 ...   # DDP over 2 nodes
# Each job runs `nodes` x `tasks_per_node` srun tasks, one per GPU; Lightning reads ranks and the master address
# from SLURM itself (SLURMEnvironment). Tasks per node, GPUs per node and nodes ARE trainer.devices and
# trainer.num_nodes: set those (not these), so the two cannot disagree. One launcher serves the whole sweep,
# so devices and num_nodes may be overridden but not swept.
# Preemption / time limit: Lightning's requeue (SLURMEnvironment auto_requeue): SLURM sends SIGUSR1
# signal_delay_s before the end, Lightning saves hpc_ckpt_<n>.ckpt in the run dir and requeues the job (same
# job id, same run dir), and the requeued run resumes from it. submitit's own requeue is off
# (max_num_timeout: 0; it would listen to USR2, which is not sent). docs/cluster.md.
defaults:
  - submitit_slurm

partition: null                  # hydra.launcher.partition=<your GPU partition>
account: null
qos: null
constraint: null                 # e.g. a100|h100
gpus_per_node: ${trainer.devices}
tasks_per_node: ${trainer.devices}
nodes: ${trainer.num_nodes}
cpus_per_task: 8                 # data-loader workers per GPU + 1 (data.num_workers)
mem_gb: null                     # null = the partition's default
timeout_min: 1440                # per job (SLURM --time); a longer run is requeued, see above
signal_delay_s: 120              # SIGUSR1 this long before the time limit
max_num_timeout: 0
additional_parameters:
  signal: USR1@${hydra.launcher.signal_delay_s}
setup: null                      # shell lines before srun, e.g. ["module load cuda", "source .venv/bin/activate"]
