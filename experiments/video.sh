#!/usr/bin/env bash
# The own-camera proof on the embedded default (docs/data.md, "Your own camera"): the demo's stage 2 trained from
# videos of the demo's world instead of its PNG tree (data=video; df3-synth format=video), three seeds per source,
# every run scored with labels on the PNG tree's val split (df3-eval data.source=synthetic data.root=<the world>).
# Sources (SOURCES, default "fps17 fps34"): fps17 (libx264 at CRF 17, as a camera records), fps34 (twice the frame
# rate, data.context_step_s unchanged), lossless17 (libx264rgb, every frame the PNG's bit for bit: the codec's share).
# The PNG-trained runs of the same recipe are make tables' table2/demo/0 and seeds/{0,1} (seeds 0, 1, 2); PNG=1 trains
# them here instead.
#   bash experiments/video.sh                          # 6 stage-2 jobs in two one-thread lanes, then 9 evaluations
#   SOURCES=lossless17 bash experiments/video.sh       # one more source; the report takes every source on disk
# Output: outputs/video/report.md (experiments/video_report.py).
set -euo pipefail
BIN=${BIN:-.venv/bin}
D=${VIDEO_DIR:-outputs/video}
T=${TABLES_DIR:-outputs/tables}
SOURCES=(${SOURCES:-fps17 fps34})
root_of() { "$BIN/python" -c "import sys; from df3.cli.synth import parse; print(parse(sys.argv[1:])[1]['root'])" "$@"; }
declare -A ARGS=([fps17]="format=video" [fps34]="format=video fps=34" [lossless17]="format=video lossless=true")
WORLD=$(root_of)                         # data/synthetic_city-<id>: the demo's world
start=$(date +%s)
"$BIN/df3-synth" > /dev/null             # the PNG tree (nothing to do when the demo ran)
COMMON=(experiment=demo stage=forecasting stage.feature_cache=true stage.context_cache=true data.augment=false
        stage.segmenter_ckpt=src/df3/assets/tiny_segmenter_synthetic.ckpt seed=0,1,2)
VIDEO=(data=video data.val_fraction=0 'stage.val_sets=[]')   # the train split's videos; scored on the PNG val split
sweep() { "$BIN/df3-train" -m "${COMMON[@]}" "$@"; }
export OMP_NUM_THREADS=1
mkdir -p "$D"
pids=()
for s in "${SOURCES[@]}"; do
  "$BIN/df3-synth" ${ARGS[$s]} > /dev/null
  root=$(root_of ${ARGS[$s]})
  sweep "${VIDEO[@]}" data.root="$root/train" hydra.sweep.dir="$D/$s" > "$D/$s.log" 2>&1 & pids+=($!)
  if [ "${#pids[@]}" -ge 2 ]; then wait "${pids[0]}" || { echo "video.sh: $D/${s}.log"; exit 1; }; pids=("${pids[@]:1}"); fi
done
if [ "${PNG:-0}" = 1 ]; then sweep hydra.sweep.dir="$D/png" > "$D/png.log" 2>&1 & pids+=($!); fi
for p in "${pids[@]}"; do wait "$p" || { echo "video.sh: a lane failed (see $D/*.log)"; exit 1; }; done
if [ "${PNG:-0}" = 1 ]; then PNG_RUNS=("$D"/png/*/); else PNG_RUNS=("$T/table2/demo/0/" "$T/seeds/0/" "$T/seeds/1/"); fi
unset OMP_NUM_THREADS
for s in "${SOURCES[@]}" png; do
  for run in "$D"/$s/*/; do
    [ -f "$run/checkpoints/last.ckpt" ] || continue
    "$BIN/df3-eval" checkpoint="$run/checkpoints/last.ckpt" data.source=synthetic data.root="$WORLD" \
        output_dir="$run/eval_png" paths.output_dir="$run/eval_png/run" > "$run/eval_png.log" 2>&1
  done
done
for run in "${PNG_RUNS[@]}"; do
  [ -f "$run/eval_png/results.json" ] || "$BIN/df3-eval" checkpoint="$run/checkpoints/last.ckpt" \
      data.source=synthetic data.root="$WORLD" output_dir="$run/eval_png" paths.output_dir="$run/eval_png/run" \
      > "$run/eval_png.log" 2>&1
done
"$BIN/python" experiments/video_report.py "$D" "${PNG_RUNS[@]}"
echo "video.sh: $(( ($(date +%s) - start) / 60 )) min"
