# df3-predict input=<video or frame folder> checkpoint_dir=<dir with forecaster.ckpt> output=<dir>
# Streams every frame through a trained forecaster (df3.deploy.stream.StreamingForecaster) and writes a video of the
# current segmentation and the forecasts at each horizon side by side, plus stream.json with per-frame latency.
defaults:
  - _self_
  - paths: default
  - hydra: default

task_name: predict
input: ???                 # a video OpenCV can read (cv2.VideoCapture) or a folder of PNG/JPG frames (sorted)
checkpoint_dir: null       # a directory with forecaster.ckpt (the demo's outputs/demo/checkpoints)
checkpoint: null           # or a forecasting .ckpt directly (df3-train's <run>/checkpoints/last.ckpt); wins
output: ${paths.output_dir}
horizons: [1, 3]           # forecast horizons in frames; t+3 rolls out on the stream's context
device: cpu                # cpu | cuda | cuda:0 | auto
dtype: float32             # float32 | bfloat16 | float16 (autocast; meant for a GPU)
max_frames: null           # stop after this many frames
on_size_change: resize     # a frame of another size than the first: resize it to the first's, or reject (stop)
fps: null                  # output video fps; null = the input video's (10 for a frame folder)
video: true                # write prediction.mp4 (mp4v; falls back to MJPG prediction.avi)
png: false                 # also write every output frame to frames/<index>.png
tile_width: 640            # each tile of the output video is at most this wide (null = the input's width)
alpha: 0.5                 # segmentation overlay opacity
progress: true             # a progress bar (rich)
actions: null              # action-conditioned checkpoints (model=df3_actions): a folder of *_vehicle.json files
                           # or a CSV with columns speed (m/s), yawRate (rad/s), one row per input frame (docs/actions.md)
action_dt: null            # seconds between two input frames (one forecast step); null = 1 / fps (fps=, or the video's)
runtime: torch             # torch (StreamingForecaster, eager PyTorch) | onnx (the exported step on onnxruntime)
onnx: null                 # runtime=onnx: the .onnx file (df3-export); null = <checkpoint_dir>/forecaster.onnx if newer
                           # than the checkpoint, else exported now into the output folder
labels: false              # also write every class map as a trainId PNG: labels/<index>_t.png, <index>_t+1.png, ...
