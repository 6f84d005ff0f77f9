# @package _global_
# The embedded default on a laptop CPU: the synthetic world (128x128 frames) and the shipped patch-8 ViT (16x16
# cells). df3-demo's stage 2, and the recipe of the shipped stage-1 checkpoint (docs/segmenter.md).
defaults:
  - override /backbone: tiny
  - override /data: synthetic
  - override /fusion: warp_xcorr   # MACF, the paper's fusion; its warp branch starts from the pixel-flow prior below

seed: 0
schedule:
  segmentation: {epochs: 90, lr: 1.0e-3, val_every: 90}
  readout: {epochs: 30, lr: 1.0e-3, val_every: 30}
  forecasting: {epochs: 60, lr: 1.0e-3, val_every: 60}   # 6 batches per epoch: 360 steps
model:
  pixel_flow: dis_fine      # the warp branch's prior: full-resolution optical flow of frames T-1 -> T per cell (df3's extension)
  context_attention: frame  # each context frame attends within itself: cheaper than joint (docs/forecaster.md)
  rollout_warp: anchor      # t+3: every step warps the last observed frame by the composed flow (df3's extension)
loss:
  supervise: last           # frame T+1 from the T context frames (the paper: all; docs/forecaster.md)
  lambda_nce: 0.0           # InfoNCE off: the paper never defines it (df3's reading: conf/loss/feature.yaml)
data:
  num_targets: 1          # stage 2 trains on frame T+1; t+3 is evaluated autoregressively
  batch_size: 8
  num_workers: 0          # decoding 128x128 PNGs is cheap; no worker processes competing for 2 cores
segmenter:
  num_queries: 32
  loss:
    num_points: 1024      # the 1/4-resolution masks have 32x32 = 1024 pixels
