# @package _global_
# How src/df3/assets/tiny_segmenter_synthetic.ckpt is made: stage 1 of experiment=demo (task queries through the
# shipped backbone's terminal blocks), trained on single frames of the family of worlds the backbone was pretrained
# on (data=synthetic_family), so that it reads any world; the demo's world (seed 0) and the other held-out seeds
# stay unseen by every shipped asset.
#   df3-train experiment=segmenter_family stage.export=src/df3/assets/tiny_segmenter_synthetic.ckpt
defaults:
  - demo
  - override /stage: segmentation
  - override /data: synthetic_family
  - _self_

schedule:
  segmentation: {epochs: 4, lr: 1.0e-3, val_every: 2}   # four passes over 4,800 frames of the 32 worlds, batch 8: 2,400 steps
stage:
  feature_cache: true      # each frame's L1 features computed once, reused by the later passes
data:
  augment: false
  max_train_samples: 4800  # evenly spread over every world and street of the family
