#!/usr/bin/env bash
# Paper vs nview fusion on the same blobs: simulate (or take the real BTS blobs) once, retrack with each mode,
# score against truth, print the table of docs/fusion-modes.md.
#   bench/compare_fusion.sh [OUTDIR] [MODES...]      (default /tmp/mvcap-fusion, modes paper nview)
# Needs ../shared/data (BTS recording and the C3D files); about 10 minutes on one core.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-/tmp/mvcap-fusion}; shift || true
MODES=${*:-paper nview}
M=.venv/bin/mvcap
SHARED=${MVCAP_SHARED:-../shared}
BTS=$SHARED/data/multiview/bts_gait9_7cam
C3D=$SHARED/data/c3d
mkdir -p "$OUT"
sim() { [ -f "$OUT/$1.mcap" ] || $M simulate "${@:2}" --out "$OUT/$1.mcap"; }
sim walk_paper --scene walk --rig paper --frames 600 --ghosts 2
sim walk_ring --scene walk --rig ring --frames 600 --ghosts 2
sim paper_scene --scene paper --rig paper --frames 600
sim hybrid_ring --scene c3d:$C3D/Walking_Hybrid_1_1.c3d --rig ring --frames 672
sim cmu85_ring --scene c3d:$C3D/85_02.c3d --rig ring --frames 810
# The hard classes of identity (issue 12): 4 ghosts, a dense cluster, fast limbs, long occlusion.
sim walk4_ring --scene walk --rig ring --frames 600 --ghosts 4
sim dense_ring --scene dense --rig ring --frames 300
sim fast_ring --scene fast --rig ring --frames 600
sim occlusion_ring --scene occlusion --rig ring --frames 720
NAMES="walk_paper walk_ring paper_scene hybrid_ring cmu85_ring walk4_ring dense_ring fast_ring occlusion_ring"
declare -A TRUTH=([walk_paper]=scene:walk [walk_ring]=scene:walk [paper_scene]=scene:paper
  [hybrid_ring]=scene:c3d:$C3D/Walking_Hybrid_1_1.c3d [cmu85_ring]=scene:c3d:$C3D/85_02.c3d
  [walk4_ring]=scene:walk [dense_ring]=scene:dense [fast_ring]=scene:fast [occlusion_ring]=scene:occlusion)
for mode in $MODES; do
  for name in $NAMES; do
    $M process --detections "$OUT/$name.mcap" --mode "$mode" --out "$OUT/${name}_$mode.mcap"
    $M evaluate "$OUT/${name}_$mode.mcap" --truth "${TRUTH[$name]}" --json "$OUT/${name}_$mode.json" > /dev/null
  done
  $M process --detections $BTS/detections_2d.npz --calibration $BTS/calibration.json --mode "$mode" \
    --out "$OUT/bts_$mode.mcap"
  $M evaluate "$OUT/bts_$mode.mcap" --truth $BTS/tracks_3d.npz --json "$OUT/bts_$mode.json" > /dev/null
  # The vendor's labels cut wherever one jumps > 30 mm in one frame (they move between physical markers).
  $M evaluate "$OUT/bts_$mode.mcap" --truth $BTS/tracks_3d.npz --cut-jumps-mm 30 \
    --json "$OUT/bts_cut_$mode.json" > /dev/null
done
.venv/bin/python - "$OUT" $MODES <<'PY'
import json, sys
out, modes = sys.argv[1], sys.argv[2:]
names = ["walk_paper", "walk_ring", "paper_scene", "hybrid_ring", "cmu85_ring", "bts", "walk4_ring", "dense_ring",
         "fast_ring", "occlusion_ring", "bts_cut"]
cols = [("rmse_mm", "RMSE mm", ".2f"), ("median_mm", "median mm", ".2f"), ("p95_mm", "p95 mm", ".2f"),
        ("mota", "MOTA", ".3f"), ("idf1", "IDF1", ".3f"), ("id_switches", "ID sw.", "d"),
        ("fragmentations", "frag.", "d"), ("tracked_share", "tracked", ".3f"),
        ("predicted_share", "predicted", ".3f"), ("false_positives", "false pos.", "d")]
print("| data | mode | " + " | ".join(c[1] for c in cols) + " |")
print("|" + " --- |" * (len(cols) + 2))
for n in names:
    for m in modes:
        d = json.load(open(f"{out}/{n}_{m}.json" if n != "bts_cut" else f"{out}/bts_cut_{m}.json"))
        print(f"| {n} | {m} | " + " | ".join(format(d[k], f) for k, _, f in cols) + " |")
PY
