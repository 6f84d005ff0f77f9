#!/usr/bin/env bash
# make tables: the paper's Tables II and III on the embedded default, from Hydra multiruns and df3-report.
# Stage 2 as df3-demo trains it (experiment=demo: the synthetic world, the shipped small ViT and shipped stage 1),
# scored at t+1 on the demo's 48 val snippets. 15 jobs:
#   table2/  the paper's five fusions (f_T shortcut, the default; no pixel-flow prior), MACF with df3's
#            constant-velocity prior (warp_xcorr_prior), and the demo's DF³ (MACF + model.pixel_flow=dis_fine)   7 jobs
#   nce/     the demo's DF³ with loss.lambda_nce=0.5 (the paper's weight of df3's InfoNCE reading; the demo: 0)  1 job
#   seeds/   the demo's DF³ (r = {1, 2, 4, 8}) again under seeds 1 and 2                2 jobs (spread of a row)
#   table3/  the demo's DF³ with the radius sets scaled to the 16-cell window           5 jobs
# On a 2-core CPU the sweeps run in two lanes of one torch thread each (LANES=1: one lane, torch's default threads):
# a stage-2 step of this size gains little from a second thread, so two one-thread jobs side by side finish in
# about the time of one two-thread job (experiments/README.md: the measured job times).
# Output: outputs/tables/report.md (+ CSVs). Extra arguments go to every job (e.g. trainer=debug for a dry run).
set -euo pipefail
BIN=${BIN:-.venv/bin}
D=${TABLES_DIR:-outputs/tables}
LANES=${LANES:-2}
COMMON=(experiment=demo stage=forecasting stage.feature_cache=true stage.context_cache=true data.augment=false
        stage.segmenter_ckpt=src/df3/assets/tiny_segmenter_synthetic.ckpt 'data.val_sets=[eval_short]')
start=$(date +%s)
sweep() { "$BIN/df3-train" -m "${COMMON[@]}" "$@"; }
lane1() {
  sweep fusion=concat,attn,warp,xcorr,warp_xcorr,warp_xcorr_prior model.pixel_flow=null \
      hydra.sweep.dir="$D/table2/paper" "${EXTRA[@]}"
  sweep hydra.sweep.dir="$D/table2/demo" "${EXTRA[@]}"
  sweep loss.lambda_nce=0.5 hydra.sweep.dir="$D/nce" "${EXTRA[@]}"
}
lane2() {
  sweep seed=1,2 hydra.sweep.dir="$D/seeds" "${EXTRA[@]}"
  sweep 'fusion.radii=[1],[1,2],[1,2,3],[1,2,3,5],[1,2,3,5,8]' hydra.sweep.dir="$D/table3" "${EXTRA[@]}"
}
EXTRA=("$@")
if [ "$LANES" -ge 2 ]; then
  mkdir -p "$D"
  export OMP_NUM_THREADS=1
  lane1 > "$D/lane1.log" 2>&1 & p1=$!
  lane2 > "$D/lane2.log" 2>&1 & p2=$!
  status=0
  wait $p1 || status=$?
  wait $p2 || status=$?
  [ "$status" -eq 0 ] || { echo "make tables: a lane failed (see $D/lane*.log)"; exit "$status"; }
else
  lane1
  lane2
fi
"$BIN/df3-report" "$D"
echo "make tables: $(( ($(date +%s) - start) / 60 )) min ($LANES lane(s))"
