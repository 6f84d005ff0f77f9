# df3-actions (python -m df3.cli.actions): does action conditioning pay on the embedded default? (issue 16, docs/actions.md)
# Trains stage 2 once per placement the way df3-demo does (from the shipped stage-1 checkpoint), writes the
# counterfactual drives of the val set, and prints/writes the tables (actions.md, actions.json in output_dir) and the
# candidate-actions figure (actions_candidates_<placement>.png). df3-actions is the same command.
# Every run is df3-train composed with `forecasting` + model.action=<placement> + `overrides`.
defaults:
  - _self_
  - paths: default
  - hydra: default

task_name: actions
actions:
  output_dir: outputs/actions
  segmenter_ckpt: ${df3_asset:tiny_segmenter_synthetic.ckpt}  # the shipped stage 1 (docs/segmenter.md)
  placements: ["off", flow]              # "off" first: the observation-only baseline every comparison is against; the
                                         # third run's four: '["off",queries,fusion,flow]' (docs/actions.md)
  overrides: []                          # added to every run, e.g. ["data.synthetic.seed=3"]
  forecasting: [experiment=actions, stage=forecasting, stage.feature_cache=true, stage.context_cache=true, data.augment=false]
  horizons: [short, mid]
  alternatives: [logged, stop, double]   # counterfactual drives scored (df3.data.synthetic.counterfactual); [] skips
  bootstrap_draws: 1000
  batch_size: 8
  flops: true                            # GFLOPs of each extra candidate action vs one full forecast
  figure_snippet: 0                      # val snippet of actions_candidates_<placement>.png (forecasts under each drive); null: none
  reuse: false                           # true: measure the checkpoints already in output_dir/checkpoints, no training
hydra:
  run:
    dir: ${actions.output_dir}/.hydra_run
