# df3-demo (make demo): the whole pipeline on the embedded default, on a CPU.
# Every stage is df3-train composed with experiment=demo plus the stage overrides below. This file composes the
# same groups as df3-train (conf/train.yaml), so what you type goes to every stage as it would to df3-train:
#   df3-demo data.synthetic.seed=3        # another world
#   df3-demo fusion=xcorr                 # another fusion
# (demo.* keys configure the demo itself; 'demo.overrides=[...]' is the same as typing them.)
defaults:
  - train
  - _self_

demo:
  output_dir: outputs/demo
  pretrain: false           # true: retrain the small backbone from scratch first (experiment=pretrain_family), then stage 1
  segmenter_ckpt: ${df3_asset:tiny_segmenter_synthetic.ckpt}  # the shipped stage 1 (docs/segmenter.md); null: train it
  readout_ckpt: ${df3_asset:tiny_readout_synthetic.ckpt}  # the shipped depth and normal read-out (docs/segmenter.md); null: train it
  dense: true               # also read the forecast as depth and normals through that read-out; false: segmentation only
  overrides: []
  pretrain_overrides: [experiment=pretrain_family]
  segmentation: [experiment=demo, stage=segmentation, stage.feature_cache=true, data.augment=false]
  readout: [experiment=demo, stage=readout, stage.feature_cache=true, data.augment=false]
  forecasting: [experiment=demo, stage=forecasting, stage.feature_cache=true, stage.context_cache=true, data.augment=false]
  floors:                   # the demo's floors, checked and printed (mIoU and MO-mIoU each)
    minutes: 15
    oracle: {miou: 65, mo_miou: 50}                       # stage-1 task queries on the true features, t+1
    copy_last_share_of_oracle: {miou: 80, mo_miou: 70}    # at most: forecasting must matter
    warp_true_gap_closed: 70                              # f_T warped by the true motion closes this much (t+1)
    df3_gap_closed: {short: 50, mid: 30}                  # % of the copy-last -> oracle gap DF³ closes
    depth_beats_copy_last: [abs_rel, delta1]              # t+1: DF³ − copy-last's 95% bootstrap interval excludes 0
  strict: false             # true: exit non-zero when a floor is missed
  ceilings: true            # synthetic world: also score f_T warped by the true motion (df3.eval.ceiling), the headroom
  unseen_seed: 9            # synthetic world: also score the forecaster on the val split of this world, which no stage
                            # trained on (a held-out seed, df3.data.synthetic.family.HELD_OUT); null: skip
hydra:
  run:
    dir: ${demo.output_dir}/.hydra_run
