#!/usr/bin/env bash
# The main job, as far as it goes today: the device report, NCC on real 7-Scenes images (a
# window of frame 0 found in frame 10 by a GPU search over shifts), the splatting demo, the
# demo map checked and opened, and the NCC, map and search benchmarks.
set -euo pipefail
cd "$(dirname "$0")/.."
ORT_DYLIB_PATH="$(bash tools/setup.sh)"
export ORT_DYLIB_PATH
DATA="${GSRELOC_DATA:-../shared/data/7scenes-chess}"
cargo build --release --quiet
./target/release/gsreloc info
./target/release/gsreloc demo ncc --query "$DATA/frame-000000.color.jpg" --reference "$DATA/frame-000010.color.jpg" --out out/ncc_demo.png
./target/release/gsreloc demo splat --rgbd "$DATA" --out out/splat_demo.png --ply out/splat_demo.ply
./target/release/gsreloc info --map maptiles/town
./target/release/gsreloc bench ncc
./target/release/gsreloc bench map --map maptiles/town
./target/release/gsreloc bench search --map maptiles/town --candidates 8 --cpu-candidates 2
