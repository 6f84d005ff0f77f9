# @package _global_
# How src/df3/assets/tiny_dinov3_synthetic.safetensors is made: conf/backbone/tiny.yaml's DINOv3-architecture ViT
# trained from scratch on single frames of a synthetic world of its own (seed 1; the demo's is seed 0).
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
    seed: 1                   # not the demo's world (seed 0): the demo's validation frames stay unseen
    num_sequences: {train: 150, val: 16}
    label_all_frames: true
