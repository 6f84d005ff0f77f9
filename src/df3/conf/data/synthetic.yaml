# The embedded default: a synthetic moving city in the Cityscapes layout, generated on first use
# (DF3DataModule.prepare_data) at root; read by the same code as real Cityscapes.
defaults:
  - data_schema   # the keys and types this group may hold (df3.utils.schemas): a misspelt key fails at composition
  - _self_

_target_: df3.data.datamodule.DF3DataModule
source: synthetic
root: ${paths.data_dir}/${df3_world:${data.synthetic}}   # synthetic_city-<id of the config below>: one folder per world
train_mode: ${stage.train_mode}   # the stage's (conf/stage/): segmentation | forecasting
val_sets: ${stage.val_sets}       # the stage's: from segmentation, eval_short, eval_mid; val loaders in this order
image_size: [128, 128]
num_context: 4
train_strides: [2, 3, 4]
target_strides: null              # forecasting training: the forecast steps' stride, drawn apart from the context's (null: the
                                  # context's own). Another stride ahead than behind is a drive the context cannot show (docs/actions.md)
eval_stride: 3
batch_size: 8
val_batch_size: null
num_workers: 2
train_split: train
val_split: val
augment: null
max_train_samples: null
max_val_samples: null
missing: strict
pin_memory: false
label_frames: any                 # stage 1 / pretraining draw any labelled frame of a training snippet
num_targets: 1                    # forecasting training: target frames after the context (> 1 with loss.supervise=rollout)
actions: false                    # ego actions per step from vehicle_sequence/ (the world writes them):
                                  # model=df3_actions needs them
targets: []                       # depth, normals: also the labelled frame's (docs/data.md, *Depth and normals*)
depth_source: disparity           # disparity: official disparity + camera files; pseudo: depth/ pseudo-labels
depth_alignment: null             # null: metric depth; median | lstsq: relative pseudo-depth, aligned per sample to score
synthetic:                        # df3.data.synthetic.SyntheticCityConfig; a different config needs another root
  seed: 0
  num_sequences: {train: 48, val: 48}
  image_size: ${..image_size}     # (H, W) of the written frames = what the models read: 16x16 cells of 8-px patches
  focal: 1.5                      # focal length / image width (37 degrees field of view)
  horizon: 0.42                   # row of the vanishing point / height
  camera_height: 1.2              # m
  hood: 0.1                       # bottom rows showing the ego vehicle (labelId "ego vehicle": ignored)
  ego_speed: [0.3, 0.9]           # m/frame at 17 fps (5 to 15 m/s) a snippet starts at
  ego_accel: [0.01, 0.03]         # m/frame^2 of a speed change
  ego_event_rate: 0.6             # share of snippets in which the ego brakes, stops or speeds up
  vehicle_speed: [0.15, 0.5]      # oncoming and crossing traffic, m/frame
  cyclist_speed: [0.1, 0.3]
  pedestrian_speed: [0.03, 0.08]
  num_objects: [6, 12]            # per snippet
  object_distance: [3.0, 15.0]    # m ahead of the camera where an object is placed in view
  class_weights: {car: 0.46, truck: 0.07, bus: 0.07, person: 0.25, rider: 0.15}
  supersample: 2                  # rendered at twice the size and area-downsampled
  label_all_frames: true          # also write labels of every frame under gtFine_sequence/
  cities: {train: [synthtown, simburg], val: [mockholm, pixelton]}
  continuous_cities: [simburg, pixelton]  # recorded as one long run (seq 000000, frame numbers keep counting)
  png_compression: 1
