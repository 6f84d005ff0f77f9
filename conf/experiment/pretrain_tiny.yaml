# @package _global_
# How src/df3/assets/tiny_dinov3_synthetic.safetensors was made: a DINOv3-architecture ViT (192 wide,
# 6 blocks, RoPE, 4 registers, layer scale) trained from scratch on single frames of the synthetic world
# (its own world: seed 1, 400 training snippets, only their annotated frames; the demo's world is seed 0).
#   df3-train experiment=pretrain_tiny stage.export=src/df3/assets/tiny_dinov3_synthetic.safetensors
defaults:
  - override /stage: pretrain
  - override /backbone: tiny
  - override /data: synthetic

seed: 0
schedule:
  pretrain: {epochs: 30, lr: 2.0e-3}
backbone:
  checkpoint: null
data:
  root: ${paths.data_dir}/synthetic_city_pretrain
  batch_size: 16
  num_workers: 2
  train_mode: segmentation
  val_sets: [segmentation]
  label_frames: annotated     # one frame per snippet: 400 distinct scenes
  synthetic:
    seed: 1
    num_sequences: {train: 400, val: 16}
    label_all_frames: false
