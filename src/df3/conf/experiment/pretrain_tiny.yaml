# @package _global_
# How src/df3/assets/tiny_dinov3_synthetic.safetensors was made: a DINOv3-architecture ViT (patch 8, 192 wide,
# 6 blocks, RoPE, 4 registers, layer scale) trained from scratch on single frames of the synthetic world
# (its own world: seed 1, 150 training snippets, any labelled frame of a snippet per draw; the demo's world is
# seed 0, so the demo's validation frames were never seen).
#   OMP_NUM_THREADS=1 df3-train experiment=pretrain_tiny stage.export=src/df3/assets/tiny_dinov3_synthetic.safetensors
defaults:
  - override /stage: pretrain
  - override /backbone: tiny
  - override /data: synthetic

seed: 0
schedule:
  pretrain: {epochs: 120, lr: 2.0e-3, val_every: 40}
backbone:
  checkpoint: null
data:
  batch_size: 16
  num_workers: 1
  train_mode: segmentation
  val_sets: [segmentation]
  label_frames: any           # a random labelled frame of a snippet per draw (single frames: no time)
  synthetic:
    seed: 1
    num_sequences: {train: 150, val: 16}
    label_all_frames: true
