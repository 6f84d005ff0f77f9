# @package _global_
# The embedded default on a laptop CPU: the synthetic world (conf/data/synthetic.yaml) and the small ViT that
# df3 pretrained on its single frames and ships (conf/backbone/tiny.yaml). df3-demo runs stage 1 and stage 2
# with this file; stage lengths are in schedule below.
defaults:
  - override /backbone: tiny
  - override /data: synthetic
  - override /fusion: warp_xcorr

seed: 0
schedule:
  segmentation: {epochs: 12, lr: 1.0e-3}
  forecasting: {epochs: 12, lr: 1.0e-3}
data:
  batch_size: 8
  num_workers: 2
segmenter:
  num_queries: 32
