# @package _global_
# How src/df3/assets/tiny_readout_synthetic.ckpt is made: the depth and normal read-out (stage=readout: per-patch
# linear heads after the shipped backbone's terminal blocks), trained on single frames of the family of worlds the
# backbone was pretrained on, as the shipped segmenter is (experiment=segmenter_family); the demo's world and the
# other held-out seeds stay unseen.
#   df3-train experiment=readout_family stage.export=src/df3/assets/tiny_readout_synthetic.ckpt
defaults:
  - demo
  - override /stage: readout
  - override /data: synthetic_family
  - _self_

schedule:
  readout: {epochs: 1, lr: 1.0e-3, val_every: 1}   # one pass over 4,800 frames of the 32 worlds, batch 8: 600 steps
stage:
  feature_cache: false     # one epoch: nothing to reuse
data:
  augment: false
  max_train_samples: 4800  # evenly spread over every world and street of the family
