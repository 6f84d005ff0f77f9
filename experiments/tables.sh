#!/usr/bin/env bash
# make tables: the paper's Tables II and III on the embedded default, from Hydra multiruns and df3-report.
# Stage 2 as df3-demo trains it (experiment=demo: the synthetic world, the shipped small ViT and shipped stage 1),
# scored at t+1 on the demo's 48 val snippets. 13 jobs of about 6 minutes each on a 2-core CPU:
#   table2/  the five fusions (f_T shortcut, the default)                              5 jobs
#   nce/     the DF³ row with loss.lambda_nce=0 (df3's InfoNCE reading switched off)    1 job
#   seeds/   the DF³ row (warp_xcorr, r = {1, 2, 4, 8}) again under seeds 1 and 2      2 jobs (spread of a row)
#   table3/  warp_xcorr with the radius sets scaled to the 16-cell window              5 jobs
# Output: outputs/tables/report.md (+ CSVs). Extra arguments go to every job (e.g. trainer=debug for a dry run).
set -euo pipefail
BIN=${BIN:-.venv/bin}
D=${TABLES_DIR:-outputs/tables}
COMMON=(experiment=demo stage=forecasting stage.feature_cache=true data.augment=false
        stage.segmenter_ckpt=src/df3/assets/tiny_segmenter_synthetic.ckpt 'data.val_sets=[eval_short]')
start=$(date +%s)
"$BIN/df3-train" -m "${COMMON[@]}" fusion=concat,attn,warp,xcorr,warp_xcorr hydra.sweep.dir="$D/table2" "$@"
"$BIN/df3-train" -m "${COMMON[@]}" fusion=warp_xcorr seed=1,2 hydra.sweep.dir="$D/seeds" "$@"
"$BIN/df3-train" -m "${COMMON[@]}" fusion=warp_xcorr 'fusion.radii=[1],[1,2],[1,2,3],[1,2,3,5],[1,2,3,5,8]' \
    hydra.sweep.dir="$D/table3" "$@"
"$BIN/df3-report" "$D"
echo "make tables: $(( ($(date +%s) - start) / 60 )) min"
