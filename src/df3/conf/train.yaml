# df3-train: compose a run from the groups below, e.g.
#   df3-train stage=segmentation
#   df3-train stage=forecasting stage.segmenter_ckpt=/path/segmenter.ckpt fusion=xcorr
#   df3-train -m experiment=ablation_fusion fusion=concat,attn,warp,xcorr,warp_xcorr
defaults:
  - _self_
  - paths: default
  - backbone: tiny
  - data: synthetic
  - segmenter: eomt
  - readout: linear
  - model: df3
  - fusion: warp_xcorr
  - loss: feature
  - stage: forecasting
  - trainer: cpu
  - logger: csv
  - callbacks: default
  - hydra: default
  - experiment: null

task_name: ${stage.name}   # names the run folder: outputs/<task_name>/runs/<time> (conf/hydra/default.yaml)
seed: 0
# per-stage length and learning rate; experiments set these (the paper: forecasting 400 epochs at 5e-5)
schedule:
  pretrain: {epochs: 30, lr: 1.0e-3, val_every: 1}
  segmentation: {epochs: 20, lr: 1.0e-4, val_every: 1}
  readout: {epochs: 20, lr: 1.0e-3, val_every: 1}
  forecasting: {epochs: 20, lr: 5.0e-5, val_every: 1}
# the models run on windows of the data image (the paper: 768x1536 as two 768x768 windows); null = whole image
window:
  size: null
  stride: null
ckpt_path: null   # resume a killed run: ckpt_path=<run dir>/checkpoints/last.ckpt
