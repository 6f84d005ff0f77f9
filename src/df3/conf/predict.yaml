# df3-predict input=<video or frame folder> checkpoint_dir=<dir with forecaster.ckpt> output=<dir>
# Streams the input's frames, one per context step (context_step_s), through a trained forecaster
# (df3.deploy.stream.StreamingForecaster) and writes a video of the current segmentation and the forecasts at each
# horizon side by side (and, with a depth read-out, their depth below), plus stream.json with per-frame latency and
# each pushed frame's source index and time.
defaults:
  - _self_
  - paths: default
  - hydra: default

task_name: predict
input: ???                 # a video OpenCV can read (cv2.VideoCapture) or a folder of PNG/JPG frames (sorted)
checkpoint_dir: null       # a directory with forecaster.ckpt (the demo's outputs/demo/checkpoints)
checkpoint: null           # or a forecasting .ckpt directly (df3-train's <run>/checkpoints/last.ckpt); wins
readout_ckpt: null         # a stage=readout checkpoint with depth (the demo's checkpoints/readout.ckpt): a second row of
                           # tiles, the frame's depth and each forecast's; null = the forecaster's own (stage.readout_ckpt)
output: ${paths.output_dir}
horizons: [1, 3]           # forecast horizons in frames; t+3 rolls out on the stream's context
device: cpu                # cpu | cuda | cuda:0 | auto
dtype: float32             # float32 | bfloat16 | float16 (autocast; meant for a GPU)
max_frames: null           # stop after this many pushed frames (context steps)
context_step_s: null       # seconds between the stream's context frames: of the input, the frames nearest t0 + k * step
                           # by timestamp are pushed (and written), the others skipped. null = the checkpoint's own
                           # spacing (data=video: its data.context_step_s; Cityscapes, synthetic: data.eval_stride
                           # frames at 17 fps, 3/17 s); every_frame = every input frame is a step;
                           # a fraction such as 2/17 is read as one. One key, not a flag beside it: "every frame" is a
                           # value of the step, so a step and every_frame can never both be set. A step shorter than
                           # the input's frame interval is refused.
input_fps: null            # a frame folder's frame rate (it has no timestamps); null = 17. A video's own timestamps
                           # are used, so it is refused with a video
on_size_change: resize     # a frame of another size than the first: resize it to the first's, or reject (stop)
fps: null                  # output video fps; null = 1 / context_step_s (every_frame: the input's)
video: true                # write prediction.mp4 (mp4v; falls back to MJPG prediction.avi)
png: false                 # also write every output frame to frames/<index>.png
tile_width: 640            # each tile of the output video is at most this wide (null = the input's width)
alpha: 0.5                 # segmentation overlay opacity
progress: true             # a progress bar (rich)
actions: null              # action-conditioned checkpoints (model=df3_actions): a folder of *_vehicle.json files
                           # or a CSV with columns speed (m/s), yawRate (rad/s), one row per input frame (docs/actions.md)
                           # (each step takes its pushed frame's row)
action_dt: null            # seconds of one forecast step; null = context_step_s (every_frame: 1 / the input's fps)
runtime: torch             # torch (StreamingForecaster, eager PyTorch) | onnx (the exported step on onnxruntime)
onnx: null                 # runtime=onnx: the .onnx file (df3-export); null = <checkpoint_dir>/forecaster.onnx if newer
                           # than the checkpoint, else exported now into the output folder
labels: false              # also write every class map as a trainId PNG: labels/<index>_t.png, <index>_t+1.png, ...
