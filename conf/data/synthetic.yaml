# The embedded default: a synthetic moving city in the Cityscapes layout, generated on first use
# (DF3DataModule.prepare_data) at root; read by the same code as real Cityscapes.
_target_: df3.data.datamodule.DF3DataModule
source: synthetic
root: ${paths.data_dir}/${df3_world:${data.synthetic}}   # synthetic_city-<id of the config below>: one folder per world
train_mode: forecasting
val_sets: [eval_short, eval_mid]
image_size: [128, 256]
num_context: 4
train_strides: [2, 3, 4]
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
synthetic:                        # df3.data.synthetic.SyntheticCityConfig; a different config needs another root
  seed: 0
  num_sequences: {train: 48, val: 48}
  image_size: [128, 256]          # (H, W) of the written frames
  ego_speed: [0.0, 8.0]           # camera speed along the street, px/frame (smooth within a snippet)
  object_speed: [8.0, 40.0]       # vehicles, px/frame relative to the ground, both directions
  cyclist_speed: [3.0, 16.0]
  pedestrian_speed: [0.5, 2.5]
  num_objects: [5, 10]            # per snippet
  class_weights: {car: 0.44, truck: 0.08, bus: 0.08, person: 0.22, rider: 0.18}
  label_all_frames: true          # also write labels of every frame under gtFine_sequence/
  cities: {train: [synthtown, simburg], val: [mockholm, pixelton]}
  continuous_cities: [simburg, pixelton]  # recorded as one long run (seq 000000, frame numbers keep counting)
  png_compression: 1
