#!/usr/bin/env bash
# The own-camera proof on the embedded default (docs/data.md, "Your own camera"): the demo's stage 2 trained from
# videos of the demo's world instead of its PNG tree (data=video; df3-synth format=video), at 17 fps and at 34 fps
# with data.context_step_s unchanged, three seeds each, every run scored with labels on the PNG tree's val split
# (df3-eval data.source=synthetic data.root=<the world>). The PNG-trained runs of the same recipe are make tables'
# table2/demo/0 and seeds/{0,1} (seeds 0, 1, 2); PNG=1 trains them here instead.
#   bash experiments/video.sh              # 6 stage-2 jobs in two one-thread lanes, then 9 evaluations
# Output: outputs/video/report.md (experiments/video_report.py).
set -euo pipefail
BIN=${BIN:-.venv/bin}
D=${VIDEO_DIR:-outputs/video}
T=${TABLES_DIR:-outputs/tables}
root_of() { "$BIN/python" -c "import sys; from df3.cli.synth import parse; print(parse(sys.argv[1:])[1]['root'])" "$@"; }
WORLD=$(root_of)                         # data/synthetic_city-<id>: the demo's world
V17=$(root_of format=video); V34=$(root_of format=video fps=34)
start=$(date +%s)
"$BIN/df3-synth" > /dev/null             # the PNG tree (nothing to do when the demo ran)
"$BIN/df3-synth" format=video > /dev/null
"$BIN/df3-synth" format=video fps=34 > /dev/null
COMMON=(experiment=demo stage=forecasting stage.feature_cache=true stage.context_cache=true data.augment=false
        stage.segmenter_ckpt=src/df3/assets/tiny_segmenter_synthetic.ckpt seed=0,1,2)
VIDEO=(data=video data.val_fraction=0 'stage.val_sets=[]')   # the train split's videos; scored on the PNG val split
sweep() { "$BIN/df3-train" -m "${COMMON[@]}" "$@"; }
export OMP_NUM_THREADS=1
mkdir -p "$D"
sweep "${VIDEO[@]}" data.root="$V17/train" hydra.sweep.dir="$D/fps17" > "$D/lane1.log" 2>&1 & p1=$!
sweep "${VIDEO[@]}" data.root="$V34/train" hydra.sweep.dir="$D/fps34" > "$D/lane2.log" 2>&1 & p2=$!
if [ "${PNG:-0}" = 1 ]; then wait $p1; sweep hydra.sweep.dir="$D/png" > "$D/lane3.log" 2>&1; PNG_RUNS=("$D"/png/*/); fi
wait $p1 || { echo "video.sh: a lane failed (see $D/lane*.log)"; exit 1; }
wait $p2 || { echo "video.sh: a lane failed (see $D/lane*.log)"; exit 1; }
[ "${PNG:-0}" = 1 ] || PNG_RUNS=("$T/table2/demo/0/" "$T/seeds/0/" "$T/seeds/1/")
unset OMP_NUM_THREADS
for run in "$D"/fps17/*/ "$D"/fps34/*/ "${PNG_RUNS[@]}"; do
  "$BIN/df3-eval" checkpoint="$run/checkpoints/last.ckpt" data.source=synthetic data.root="$WORLD" \
      output_dir="$run/eval_png" paths.output_dir="$run/eval_png/run" > "$run/eval_png.log" 2>&1
done
"$BIN/python" experiments/video_report.py "$D" "${PNG_RUNS[@]}"
echo "video.sh: $(( ($(date +%s) - start) / 60 )) min"
