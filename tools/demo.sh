#!/usr/bin/env bash
# The main job: the device report, NCC on real 7-Scenes images (a window of frame 0 found in
# frame 10 by a GPU search over shifts), the splatting demo, the demo map checked and opened,
# the NCC, map, search and tracking benchmarks; then the tracking daemon on the committed
# demo map over a stretch of the synthetic revisit drive, evaluated against its ground truth
# (the paper's Table II).
set -euo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
bash tools/setup.sh >/dev/null
DATA="${GSRELOC_DATA:-tests/data/7scenes-chess}"
cargo build --release --quiet
cargo build --release --quiet -p gsreloc-synth
./target/release/gsreloc info
./target/release/gsreloc demo ncc --query "$DATA/frame-000000.color.jpg" --reference "$DATA/frame-000010.color.jpg" --out out/ncc_demo.png
./target/release/gsreloc demo splat --rgbd "$DATA" --out out/splat_demo.png --ply out/splat_demo.ply
./target/release/gsreloc info --map maptiles/town
./target/release/gsreloc bench ncc
./target/release/gsreloc bench map --map maptiles/town
./target/release/gsreloc bench search --map maptiles/town --candidates 8 --cpu-candidates 2
./target/release/gsreloc bench track --frames 40
# A stretch of the revisit drive (the town of the demo map: same seed), tracked on lavapipe.
FRAMES="${GSRELOC_DEMO_FRAMES:-1000-1009}"
./target/release/gsreloc-synth --out out/revisit --frames "$FRAMES"
mkdir -p out/track
./target/release/gsreloc track --map maptiles/town --source replay:out/revisit --frames "$FRAMES" \
  --every-frame --config tools/track_lavapipe.toml \
  --sink tum:out/track/est.tum --sink jsonl:- --gt-out out/track/gt.tum > out/track/status.jsonl
./target/release/gsreloc eval live --gt out/track/gt.tum --est out/track/est.tum --out out/track \
  || echo "demo: no tracked pose to evaluate (see out/track/status.jsonl)"
echo "tools/demo.sh: done in $(( $(date +%s) - start )) s"
