# @package _global_
# Table I: DINOv3 ViT-B/16 on Cityscapes (768x1536 as two 768x768 windows) with the paper's hyper-parameters,
# scored at the labels' native 1024x2048. Needs a GPU, the real dataset and weights (experiments/README.md).
defaults:
  - override /backbone: dinov3_vitb16
  - override /data: cityscapes
  - override /fusion: warp_xcorr
  - override /trainer: gpu

seed: 0
window:
  size: [768, 768]
  stride: [768, 768]
schedule:
  segmentation: {epochs: 50, lr: 1.0e-4}
  forecasting: {epochs: 400, lr: 5.0e-5}   # AdamW, cosine + warm-up (conf/stage/forecasting.yaml)
data:
  image_size: [768, 1536]
  batch_size: 2
  num_workers: 8
loss:
  lambda_huber: 0.5
  lambda_nce: 0.5
  supervise: all          # Eq. 8 sums over every context timestep; the ablations inherit it
segmenter:
  num_queries: 100
