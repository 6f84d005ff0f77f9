# @package _global_
# Action-conditioned stage 2 on the embedded default: the demo's recipe at twice the steps, the forecaster of
# model=df3_actions, and the ego's action of every step read from the world's vehicle files (docs/actions.md).
defaults:
  - /experiment/demo
  - override /model: df3_actions
  - override /fusion: warp_xcorr_prior  # the action's ego flow is the warp's prior; the pixel-flow prior is not used

model:
  pixel_flow: null  # the pixel-flow prior is the last context step's; the action extension predicts its own
data:
  actions: true
  target_strides: [2, 3, 4]  # the forecast step's stride drawn apart from the context's: the action tells what the context cannot
schedule:
  forecasting: {epochs: 120, val_every: 120}  # 720 steps (docs/actions.md)
