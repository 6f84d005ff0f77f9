# df3-actions: stage 2 trained once per row of actions.runs the way df3-demo trains it (from the shipped stage 1),
# then the rows scored on the val set and on its counterfactual drives (docs/actions.md, actions.{md,json}).
defaults:
  - _self_
  - paths: default
  - hydra: default

task_name: actions
actions:
  output_dir: outputs/actions
  segmenter_ckpt: ${df3_asset:tiny_segmenter_synthetic.ckpt}  # the shipped stage 1 (docs/segmenter.md)
  runs: ["off", flow]                    # the rows trained and measured, in order ("off" first: the paper's model)
  run_overrides:                         # what each row trains with
    "off": [model=df3]
    flow: [model=df3_actions]
  overrides: []                          # added to every run, e.g. ["data.synthetic.seed=3"]
  forecasting: [experiment=actions, stage=forecasting, stage.feature_cache=true, stage.context_cache=true, data.augment=false]
  horizons: [short, mid]
  alternatives: [logged, stop, double]   # counterfactual drives scored (df3.data.synthetic.counterfactual); [] skips
  bootstrap_draws: 1000
  batch_size: 8
  flops: true                            # GFLOPs of each extra candidate action vs one full forecast
  figure_snippet: 0                      # val snippet of actions_candidates_<run>.png (forecasts under each drive); null: none
  reuse: false                           # true: measure the checkpoints already in output_dir/checkpoints, no training
hydra:
  run:
    dir: ${actions.output_dir}/.hydra_run
