# df3-demo (make demo): the whole pipeline on the embedded default, on a CPU.
# Every stage is df3-train composed with experiment=demo plus the stage overrides below; add your own to all
# stages with 'demo.overrides=["data.synthetic.seed=3"]' (e.g. another world, faster objects).
defaults:
  - _self_
  - paths: default
  - hydra: default

stage:
  name: demo
demo:
  output_dir: outputs/demo
  pretrain: false           # true: retrain the small backbone from scratch first (experiment=pretrain_tiny)
  overrides: []
  pretrain_overrides: [experiment=pretrain_tiny]
  segmentation: [experiment=demo, stage=segmentation]
  forecasting: [experiment=demo, stage=forecasting, stage.feature_cache=true, data.augment=false]
  floors:
    minutes: 15
    short_gap_closed_pct: 60   # DF³ closes this share of the copy-last -> oracle gap (mIoU and MO-mIoU)
    mid_beats_copy_last: true
  strict: false             # true: exit non-zero when a floor is missed
  ceilings: true            # synthetic world: also score f_T warped by the true motion (df3.ceiling), the headroom
hydra:
  run:
    dir: ${demo.output_dir}/.hydra_run
