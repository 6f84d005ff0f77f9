# df3-eval checkpoint=<forecasting .ckpt> horizon=short|mid|both
# Scores oracle, copy-last and DF³ rows with the checkpoint's own config (data, backbone, window) unless
# overridden here (e.g. data.root=..., data.max_val_samples=...), and the feature-level rows (cosine and loss terms
# of copy-last and DF³, DF³ − copy-last with its paired bootstrap interval), which need no labels:
#   df3-eval checkpoint=<.ckpt> data.source=video data.root=/path/to/videos data.val_fraction=1
defaults:
  - paths: default
  - trainer: cpu
  - hydra: default
  - _self_                # after trainer: one validation pass, not the stage schedule trainer/cpu.yaml reads

checkpoint: ???
readout_ckpt: null         # a stage=readout checkpoint on the same backbone: depth and normal rows too, whatever read-out
                           # the forecaster was trained with (null: its own, stage.readout_ckpt, if any)
horizon: both
task_name: eval
trainer:
  max_epochs: 1
  check_val_every_n_epoch: 1
data:            # overrides merged into the checkpoint's data config (null = keep the checkpoint's)
  source: null   # another source than the checkpoint's (e.g. video, df3.data.video) needs data.root with it
  root: null     # a synthetic world is generated only at a root given here; the checkpoint's must already exist
  val_fraction: null     # data.source=video: the share of sources scored (1: every one; the split is by source)
  context_step_s: null   # data.source=video: seconds per context step (the datamodule's default: 3/17)
  frames_fps: null       # data.source=video: the frame rate of a folder of frames
  index_dir: null        # data.source=video: where the index and split.json are written (default <root>/.df3_index)
  missing: null          # skip|strict: bad sources left out with a warning, or refused
  val_batch_size: null
  max_val_samples: null
  num_workers: null
  score_at: null   # native: score at the labels' resolution (Cityscapes' default); model: at data.image_size (fast)
  depth_source: null     # disparity|pseudo: which depth labels (docs/data.md, Depth and normals)
  depth_alignment: null  # median|lstsq: relative pseudo-depth, aligned per sample before scoring
  synthetic:       # keys of the checkpoint's synthetic world changed, e.g. data.synthetic.seed=3: another world of the
    seed: null     # same generator, read (and generated) at data.root or ${paths.data_dir}/<its folder>
model:           # overrides of the checkpoint's model config (null = keep the checkpoint's)
  context_attention: null   # joint|frame|causal: the same weights on another context (no parameters depend on
                            # it); e.g. a joint model trained with loss.supervise=all saw the frame-causal context:
                            # model.context_attention=causal scores it on the context it was trained on
  rollout_warp: null        # chain|anchor: what a t+3 rollout's warp samples (no parameters depend on it)
output_dir: ${paths.output_dir}
