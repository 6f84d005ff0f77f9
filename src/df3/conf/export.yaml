# df3-export checkpoint_dir=<dir with forecaster.ckpt> format=onnx
# Writes the whole streaming step (frame + state -> class maps, logits and forecasts at t, t+1, t+3 + the new state)
# as one ONNX graph that onnxruntime runs without torch (df3.deploy.export, df3.deploy.onnx_runner; docs/deployment.md).
defaults:
  - _self_
  - paths: default
  - hydra: default

task_name: export
checkpoint_dir: null       # a directory with forecaster.ckpt (the demo's outputs/demo/checkpoints)
checkpoint: null           # or a forecasting .ckpt directly (df3-train's <run>/checkpoints/last.ckpt); wins
format: onnx               # the one format written
output: null               # the .onnx file; null = beside the checkpoint: <checkpoint_dir>/forecaster.onnx, <run>/last.onnx
horizons: [1, 3]           # forecast horizons in frames, fixed in the graph
exporter: torchscript      # torchscript (torch.onnx.export(dynamo=False), a trace) | dynamo (torch.export + onnxscript)
verify: true               # stream verify_frames random frames through the file and through torch, and compare
verify_frames: 8           # at least model.num_context + 1, so that the state's ring wraps
