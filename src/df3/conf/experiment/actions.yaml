# @package _global_
# Action-conditioned stage 2 on the embedded default (docs/actions.md): model.action=flow (below) and the demo's recipe (experiment=demo: shipped
# small ViT, its stage-2 loss and schedule at twice the steps, frame-local context attention) with the ego's action of every step read
# from the world's vehicle files. Pick the placement with model.action=off|queries|fusion|flow, e.g.
#   df3-train experiment=actions stage=forecasting model.action=fusion stage.segmenter_ckpt=<stage-1 .ckpt>
# df3-actions (python -m df3.cli.actions) trains each placement of actions.placements from the shipped stage 1 and measures them.
defaults:
  - /experiment/demo

data:
  actions: true
  target_strides: [2, 3, 4]  # the forecast step's stride drawn apart from the context's: a clip drives on at another speed than its
                             # context shows, so the action says what the context cannot (docs/actions.md, Fifth run)
schedule:
  forecasting: {epochs: 120, val_every: 120}  # 720 steps, twice the demo's: at 360 flow trailed warp_ego's t+3 MO-mIoU (-0.3), at 720 it ties
                                              # (+0.0) and off gains less than flow (docs/actions.md, Sixth run); the demo keeps 360
model:
  action: flow            # the best of the placements measured on the embedded default (docs/actions.md, Results)
