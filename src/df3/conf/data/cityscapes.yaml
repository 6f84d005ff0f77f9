# Real Cityscapes (users bring it): leftImg8bit_sequence/ and gtFine/ under paths.cityscapes_root
# (CITYSCAPES_ROOT). mean/std come from the backbone's pretrained config, passed by the training CLI.
defaults:
  - data_schema   # the keys and types this group may hold (df3.utils.schemas): a misspelt key fails at composition
  - _self_

_target_: df3.data.datamodule.DF3DataModule
source: cityscapes
root: ${paths.cityscapes_root}
synthetic: null
train_mode: ${stage.train_mode}   # the stage's (conf/stage/): segmentation | forecasting
val_sets: ${stage.val_sets}       # the stage's: from segmentation, eval_short, eval_mid; val loaders in this order
image_size: [768, 1536]           # paper scale; the model runs it as two 768x768 windows
score_at: native                  # validation scores at the labels' 1024x2048, logits upsampled (DINO-Foresight's
                                  # protocol); model: labels resized to image_size (faster, not the protocol)
num_context: 4
train_strides: [2, 3, 4]
target_strides: null              # forecasting training: the forecast steps' stride, drawn apart from the context's (null: the
                                  # context's own). Another stride ahead than behind is a drive the context cannot show (docs/actions.md)
eval_stride: 3
batch_size: 1
val_batch_size: null              # null: same as batch_size
num_workers: 8
train_split: train
val_split: val
augment: null                     # null: flip + crop on the train split only
max_train_samples: null
max_val_samples: null
missing: strict                   # strict: a snippet with a missing frame raises; skip: skip and count it
pin_memory: true
label_frames: annotated           # real Cityscapes labels only the 20th frame of each snippet
num_targets: 1                    # forecasting training: target frames after the context (> 1 with loss.supervise=rollout)
actions: false                    # ego actions per step from vehicle_sequence/ (Cityscapes' vehicle_sequence package):
                                  # model=df3_actions needs them
targets: []                       # depth, normals: also the labelled frame's (docs/data.md, *Depth and normals*)
depth_source: disparity           # disparity: official disparity + camera files; pseudo: depth/ pseudo-labels
depth_alignment: null             # null: metric depth; median | lstsq: relative pseudo-depth, aligned per sample to score
