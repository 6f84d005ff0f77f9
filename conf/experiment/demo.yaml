# @package _global_
# The embedded default on a laptop CPU: the synthetic world (conf/data/synthetic.yaml) and the small ViT that
# df3 pretrained on its single frames and ships (conf/backbone/tiny.yaml). df3-demo runs stage 1 and stage 2
# with this file. Stage 2 trains without augmentation so the frozen backbone's L1 features of every frame are
# computed once (stage.feature_cache, applied by df3-demo to stage 2).
defaults:
  - override /backbone: tiny
  - override /data: synthetic
  - override /fusion: warp_xcorr

seed: 0
schedule:
  segmentation: {epochs: 50, lr: 1.0e-3, val_every: 50}
  forecasting: {epochs: 60, lr: 1.0e-3, val_every: 60}
data:
  batch_size: 8
  num_workers: 0          # decoding 128x256 PNGs is cheap; no worker processes competing for 2 cores
segmenter:
  num_queries: 32
  loss:
    num_points: 1024      # the 1/4-resolution masks have 32x64 = 2048 pixels
