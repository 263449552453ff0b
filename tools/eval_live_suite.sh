#!/usr/bin/env bash
# The tracker on every drive it is judged on, three start priors each, one table of mean and
# spread: so that no change is judged on the one drive it was made for.
#
#   tools/eval_live_suite.sh OUT [NAME MAP DATASET FRAMES [CONFIG [--rgbd]]]...
#
# Each drive is five or six words: a name, the map, the dataset root, the frames (a-b, or
# `query` for the manifest's query drive), the config (default tools/track_lavapipe.toml)
# and `--rgbd` for a 7-Scenes dataset. Without drives it runs the synthetic town's:
#   revisit   maptiles/town      $TOWN  (gsreloc-synth --out $TOWN --frames 1000-1237)
#   opposite  maptiles/town      $OPPOSITE (gsreloc-synth --out $OPPOSITE --frames 2000-2029)
#   town2     $TOWN2_MAP         $TOWN2 (gsreloc-synth --seed 2 --out $TOWN2, baked with
#                                         gsreloc-pack with the demo map's recipe, maptiles/README.md)
# Writes OUT/<name>_s<seed>/ (est.tum, gt.tum, poses.jsonl, eval/) and OUT/table.txt.
# SEEDS (default "1 2 3") names the start priors: the tracker is chaotic (a change in the
# last bits moves a drive's APE by 0.005-0.01 m), so a change close to the spread wants more.
# STRIDE=N tracks one frame in N (`--every-frame --stride N`): how the 10 Hz replay fares on a
# machine that keeps up with one frame in N, the same on every run (the paced replay moves
# with the machine's hour; on this 2-core one it keeps up with one in two to five).
set -euo pipefail
OUT=${1:?usage: tools/eval_live_suite.sh OUT [NAME MAP DATASET FRAMES [CONFIG [--rgbd]]]...}
shift
ROOT=$(cd "$(dirname "$0")/.." && pwd)
BIN=${GSRELOC:-$ROOT/target/release/gsreloc}
[ -x "$BIN" ] || { echo "$BIN: not built (cargo build --release)" >&2; exit 1; }
mkdir -p "$OUT"

drives=()
if [ $# -eq 0 ]; then
  drives+=("revisit|$ROOT/maptiles/town|${TOWN:?set TOWN to the root of the synthetic town}|query|$ROOT/tools/track_lavapipe.toml|")
  drives+=("opposite|$ROOT/maptiles/town|${OPPOSITE:-$TOWN}|2000-2029|$ROOT/tools/track_lavapipe.toml|")
  if [ -n "${TOWN2:-}" ]; then
    drives+=("town2|${TOWN2_MAP:?set TOWN2_MAP to the map of the second town}|$TOWN2|query|$ROOT/tools/track_lavapipe.toml|")
  fi
else
  while [ $# -ge 4 ]; do
    name=$1 map=$2 data=$3 frames=$4; shift 4
    cfg=$ROOT/tools/track_lavapipe.toml rgbd=
    if [ $# -gt 0 ] && [ "${1#--}" = "$1" ] && [ -f "$1" ]; then cfg=$1; shift; fi
    if [ $# -gt 0 ] && [ "$1" = --rgbd ]; then rgbd=--rgbd; shift; fi
    drives+=("$name|$map|$data|$frames|$cfg|$rgbd")
  done
  [ $# -eq 0 ] || { echo "left over: $* (a drive is NAME MAP DATASET FRAMES [CONFIG [--rgbd]])" >&2; exit 2; }
fi

# One run: the figures as "frames_with_pose frames ape rpe nees_position nees_rotation wall".
run() {
  local name=$1 map=$2 data=$3 frames=$4 cfg=$5 rgbd=$6 seed=$7
  local dir=$OUT/${name}_s$seed
  mkdir -p "$dir"
  cp "$cfg" "$dir/cfg.toml"
  printf '\n[replay]\nseed = %s\n' "$seed" >> "$dir/cfg.toml"
  local range=()
  [ "$frames" = query ] || range=(--frames "$frames")
  [ -z "${STRIDE:-}" ] || range+=(--stride "$STRIDE")
  local t0=$SECONDS
  "$BIN" track --map "$map" --source "replay:$data" $rgbd "${range[@]}" --every-frame \
    --config "$dir/cfg.toml" --sink "tum:$dir/est.tum" --sink jsonl:- --gt-out "$dir/gt.tum" \
    > "$dir/poses.jsonl" 2> "$dir/track.log"
  local wall=$((SECONDS - t0))
  "$BIN" eval live --gt "$dir/gt.tum" --est "$dir/est.tum" --poses "$dir/poses.jsonl" \
    --out "$dir/eval" > "$dir/eval.txt" 2>&1 || true
  python3 - "$dir" "$wall" <<'EOF'
import json, sys
d, wall = sys.argv[1], sys.argv[2]
frames = sum(1 for l in open(d + "/gt.tum") if l.strip() and not l.startswith("#"))
posed = sum(1 for l in open(d + "/est.tum") if l.strip() and not l.startswith("#"))
try:
    t = json.load(open(d + "/eval/table.json")); ape, rpe = t["ape"]["rmse"], t["rpe"]["rmse"]
except Exception:
    ape = rpe = float("nan")
try:
    n = json.load(open(d + "/eval/nees.json")); np_, nr = n["position_mean"], n["rotation_mean"]
except Exception:
    np_ = nr = float("nan")
print(posed, frames, ape, rpe, np_, nr, wall)
EOF
}

for d in "${drives[@]}"; do
  IFS='|' read -r name map data frames cfg rgbd <<< "$d"
  for seed in ${SEEDS:-1 2 3}; do
    echo "$name seed $seed: $(run "$name" "$map" "$data" "$frames" "$cfg" "$rgbd" "$seed")" \
      | tee -a "$OUT/runs.txt"
  done
done

python3 - "$OUT/runs.txt" <<'EOF' | tee "$OUT/table.txt"
import math, sys
from collections import OrderedDict
runs = OrderedDict()
for line in open(sys.argv[1]):
    name, rest = line.split(" seed ", 1)
    seed, figs = rest.split(": ", 1)
    runs.setdefault(name, []).append([float(x) for x in figs.split()])
def ms(xs, digits=4):
    xs = [x for x in xs if not math.isnan(x)]
    if not xs:
        return "n/a"
    m = sum(xs) / len(xs)
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return f"{m:.{digits}f} sd {sd:.{digits}f}"
print("drive      runs  with a pose          APE RMSE (m)         RPE RMSE (m)         NEES position      NEES rotation      wall (s)")
for name, rs in runs.items():
    posed = " ".join(f"{int(r[0])}/{int(r[1])}" for r in rs)
    print(f"{name:10s} {len(rs):4d}  {posed:20s} {ms([r[2] for r in rs]):20s} {ms([r[3] for r in rs]):20s} "
          f"{ms([r[4] for r in rs]):18s} {ms([r[5] for r in rs]):18s} {ms([r[6] for r in rs], 0)}")
EOF
