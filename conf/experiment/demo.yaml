# @package _global_
# The embedded default on a laptop CPU: the synthetic world (conf/data/synthetic.yaml) and the small ViT that
# df3 pretrained on its single frames and ships (conf/backbone/tiny.yaml). df3-demo runs stage 1 and stage 2
# with this file. Stage 2 trains without augmentation so the frozen backbone's L1 features of every frame are
# computed once (stage.feature_cache, applied by df3-demo to stage 2). Stage 2 trains on 3-step autoregressive
# rollouts (loss.supervise=rollout, df3's extension; the paper supervises one step): trained on one step only,
# the t+3 rollout drifted below copy-last on this world (docs/forecaster.md).
defaults:
  - override /backbone: tiny
  - override /data: synthetic
  - override /fusion: warp_xcorr

seed: 0
schedule:
  segmentation: {epochs: 50, lr: 1.0e-3, val_every: 50}
  forecasting: {epochs: 40, lr: 1.0e-3, val_every: 40}
loss:
  supervise: rollout
data:
  num_targets: 3          # stage 2: the 3 frames after the context, forecast autoregressively (t+1..t+3)
  batch_size: 8
  num_workers: 0          # decoding 128x256 PNGs is cheap; no worker processes competing for 2 cores
segmenter:
  num_queries: 32
  loss:
    num_points: 1024      # the 1/4-resolution masks have 32x64 = 2048 pixels
