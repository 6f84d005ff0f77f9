# @package _global_
# The embedded default on a laptop CPU: the synthetic world (conf/data/synthetic.yaml, 128x128 frames) and the
# small patch-8 ViT that df3 pretrained on its single frames and ships (conf/backbone/tiny.yaml): 16x16 cells.
# df3-demo runs stage 2 with this file, from the shipped stage-1 checkpoint (made with this file too:
# docs/segmenter.md). Both stages train without augmentation, so the frozen backbone's L1 features of every frame
# are computed once (stage.feature_cache). Stage 2: 360 steps, each frame T+1 from the T context frames
# (loss.supervise=last; the paper supervises every context step one frame ahead, loss.supervise=all), with the
# InfoNCE term off (loss.lambda_nce=0: the paper never defines it; df3's reading costs MO-mIoU here). A step of
# 3-step rollouts (loss.supervise=rollout data.num_targets=3) costs three times as much and, measured at the same
# step count, gives the same t+1 and t+3 rows (docs/forecaster.md, *Stage 2's budget*), so the demo spends its
# minutes on steps. Its context attends within each frame (model.context_attention=frame: at 16x16 cells a joint
# pass over T x N context tokens costs 1.6x more per step). Its MACF's flow starts at the constant-velocity prior
# (fusion=warp_xcorr_prior, df3's extension): the paper's flow branch learns almost no motion on this world, and
# with the prior DF³ closes 20 % / 43 % of the t+1 gap instead of 5 % / 18 % (docs/forecaster.md, *The flow branch*).
# Its rollouts warp the last observed frame by the composed flow (model.rollout_warp=anchor, df3's extension; the
# paper's chain resamples each forecast again): the same t+1, and t+3 26.2 / 21.5 instead of 24.8 / 21.1
# (docs/forecaster.md, *The rollout's warp*).
defaults:
  - override /backbone: tiny
  - override /data: synthetic
  - override /fusion: warp_xcorr_prior

seed: 0
schedule:
  segmentation: {epochs: 90, lr: 1.0e-3, val_every: 90}
  forecasting: {epochs: 60, lr: 1.0e-3, val_every: 60}   # 6 batches per epoch: 360 steps
model:
  context_attention: frame
  rollout_warp: anchor    # t+3: each rollout step's warp samples the last observed frame by the composed flow (df3's extension)
loss:
  supervise: last
  lambda_nce: 0.0
data:
  num_targets: 1          # stage 2 trains on frame T+1; t+3 is evaluated autoregressively
  batch_size: 8
  num_workers: 0          # decoding 128x128 PNGs is cheap; no worker processes competing for 2 cores
segmenter:
  num_queries: 32
  loss:
    num_points: 1024      # the 1/4-resolution masks have 32x32 = 1024 pixels
