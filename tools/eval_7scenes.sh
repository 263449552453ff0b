#!/usr/bin/env bash
# The real-data evaluation on 7-Scenes chess, own split: a map of frames 0-498, queries from
# 500-998 (none of them in the map). Usage:
#   tools/eval_7scenes.sh MAP [DATASET] [OUT]
# MAP: a tile set baked with `gsreloc-pack --rgbd --frames 0-498` (docs/results.md has the
# recipe); DATASET: the whole sequence (default $GSRELOC_DATA); OUT: default out/eval_7scenes.
# For seeds 1, 2, 3 of the priors it runs, each into its own folder:
#   refine/    every 10th second-half frame from ±15 cm and ±10 degrees, refinement only;
#   recover/   the same queries from ±50 cm and ±30 degrees, with the recovery search;
#   baseline/  the render-free keyframe baseline (nearest map frame, XFeat, PnP) from ±15 cm;
# and once, over frames 500-998:
#   track/           gsreloc track --rgbd on the map, then eval live;
#   track_baseline/  the keyframe baseline chained from frame to frame, then eval live.
# Each command's summary is printed; per-query figures are in each folder's queries.csv.
set -euo pipefail
cd "$(dirname "$0")/.."
MAP="${1:?usage: tools/eval_7scenes.sh MAP [DATASET] [OUT]}"
DATA="${2:-${GSRELOC_DATA:?the whole 7-Scenes chess sequence: pass DATASET or set GSRELOC_DATA}}"
OUT="${3:-out/eval_7scenes}"
BIN=./target/release/gsreloc
QUERIES=(--frames 500-998 --every 5)
mkdir -p "$OUT"
for seed in 1 2 3; do
  echo "== seed $seed: refinement from ±15 cm, ±10 degrees"
  $BIN eval single --map "$MAP" --dataset "$DATA" --rgbd "${QUERIES[@]}" --noise-xy 0.15 \
    --noise-yaw 10 --range 0 --step-yaw 360 --radius 10 --seed "$seed" \
    --out "$OUT/refine/$seed" | grep -E "Field metrics|Cost"
  echo "== seed $seed: from ±50 cm, ±30 degrees, with the recovery"
  $BIN eval single --map "$MAP" --dataset "$DATA" --rgbd "${QUERIES[@]}" --noise-xy 0.5 \
    --noise-yaw 30 --range 0.5 --yaw-range 30 --step-yaw 360 --radius 10 --seed "$seed" \
    --out "$OUT/recover/$seed" | grep -E "Field metrics|Cost"
  echo "== seed $seed: the keyframe baseline from ±15 cm, ±10 degrees"
  $BIN eval keyframe-baseline --dataset "$DATA" --map-frames 0-498 "${QUERIES[@]}" \
    --seed "$seed" --out "$OUT/baseline/$seed" | grep "Keyframe baseline"
done
echo "== tracking frames 500-998 on the map"
mkdir -p "$OUT/track"
$BIN track --map "$MAP" --source "replay:$DATA" --rgbd --frames 500-998 --every-frame \
  --config tools/track_7scenes.toml --sink "tum:$OUT/track/est.tum" \
  --gt-out "$OUT/track/gt.tum" > "$OUT/track/status.jsonl"
$BIN eval live --gt "$OUT/track/gt.tum" --est "$OUT/track/est.tum" --out "$OUT/track"
echo "== the keyframe baseline chained over frames 500-998"
$BIN eval keyframe-baseline --dataset "$DATA" --map-frames 0-498 --frames 500-998 --track \
  --noise-xy 0.02 --noise-yaw 1 --out "$OUT/track_baseline" | grep -E "Keyframe|tracked"
$BIN eval live --gt "$OUT/track_baseline/gt.tum" --est "$OUT/track_baseline/est.tum" \
  --out "$OUT/track_baseline"
