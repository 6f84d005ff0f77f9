# Unlabeled video (df3.data.video): the video files (mp4, avi, mkv, read with PyAV) and folders of frames under
# root, for stage 2 (stage=forecasting; without stage.segmenter_ckpt validation reports feature cosine only).
# Time is in seconds: a context step is context_step_s, and the strides below are read in units where eval_stride
# is one step. Each source is indexed once (timestamps, keyframes) in index_dir; split.json there lists the split.
defaults:
  - data_schema   # the keys and types this group may hold (df3.utils.schemas): a misspelt key fails at composition
  - _self_

_target_: df3.data.datamodule.DF3DataModule
source: video
root: ${paths.data_dir}/videos    # a folder of videos and/or frame folders, searched recursively
videos: null                      # or the sources to read, relative to root: [robot/run1.mp4, robot/frames_03]
index_dir: null                   # null: ${data.root}/.df3_index
val_fraction: 0.2                 # sources whose path hashes below it are the val split
context_step_s: 0.17647058823529413   # 3/17 s: Cityscapes' stride 3 at 17 fps
frames_fps: 17.0                  # the frame rate of a folder of frames
synthetic: null
train_mode: ${stage.train_mode}   # the stage's: forecasting (no labels)
val_sets: ${stage.val_sets}       # the stage's: from eval_short, eval_mid (the protocol in seconds)
image_size: [128, 128]            # frames are resized (and, in training, cropped) to this
score_at: model
num_context: 4
train_strides: [2, 3, 4]          # x context_step_s / eval_stride: 2/17, 3/17, 4/17 s per training step
target_strides: null
eval_stride: 3                    # the stride that is one context step
batch_size: 8
val_batch_size: null
num_workers: 2
train_split: train
val_split: val
augment: null                     # null: flip + crop on the training clips only
max_train_samples: null
max_val_samples: null
missing: skip                     # skip: bad sources left out with one warning listing them; strict: refused
pin_memory: false
label_frames: any                 # unused: video has no labels
num_targets: 1
actions: false                    # no odometry in a video
