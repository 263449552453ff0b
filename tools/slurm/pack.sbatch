#!/usr/bin/env bash
# gsreloc-pack as a Slurm job array: one array task per job of a plan (`gsreloc-pack plan`),
# then `merge` once every task has succeeded (a dependency, afterok).
#
#   bash tools/slurm/pack.sbatch PLAN.json SHARDS_DIR OUT_MAP [SBATCH_ARGS...]
#
# run by hand, submits the array and the merge and prints their job ids; Slurm then runs
# this same file for each task (SLURM_ARRAY_TASK_ID set: `gsreloc-pack train`, which reads
# the index itself) and for the merge (GSRELOC_PACK_STEP=merge). Each task writes its shard
# to SHARDS_DIR/I and its log to SHARDS_DIR/I.log. GSRELOC_PACK names the binary (default:
# target/release/gsreloc-pack beside this file's repository).
#SBATCH --job-name=gsreloc-pack
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=1
set -euo pipefail

plan=${1:?usage: pack.sbatch PLAN.json SHARDS_DIR OUT_MAP [SBATCH_ARGS...]}
shards=${2:?usage: pack.sbatch PLAN.json SHARDS_DIR OUT_MAP [SBATCH_ARGS...]}
out=${3:?usage: pack.sbatch PLAN.json SHARDS_DIR OUT_MAP [SBATCH_ARGS...]}
shift 3
here=${SLURM_SUBMIT_DIR:-$PWD}
pack=${GSRELOC_PACK:-$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)/target/release/gsreloc-pack}

if [[ -n "${SLURM_ARRAY_TASK_ID:-}" ]]; then
  # One job of the plan: the index comes from Slurm's variable.
  cd "$here"
  exec "$pack" train --plan "$plan" --out "$shards/$SLURM_ARRAY_TASK_ID"
fi

if [[ "${GSRELOC_PACK_STEP:-}" == merge ]]; then
  cd "$here"
  # Every shard folder there; merge names a job that has none.
  exec "$pack" merge --plan "$plan" --out "$out" "$shards"/*/
fi

# Run by hand: submit the array, then the merge after it.
[[ -x "$pack" ]] || { echo "pack.sbatch: $pack is not an executable (build it, or set GSRELOC_PACK)" >&2; exit 2; }
[[ -f "$plan" ]] || { echo "pack.sbatch: no plan at $plan (gsreloc-pack plan ... --out $plan)" >&2; exit 2; }
# The array's size: one task per job of the plan.
jobs=$("$pack" jobs "$plan")
(( jobs > 0 )) || { echo "pack.sbatch: $plan has no jobs" >&2; exit 2; }
mkdir -p "$shards"
self=$(realpath "${BASH_SOURCE[0]}")
array=$(sbatch --parsable --array="0-$((jobs - 1))" --output="$shards/%a.log" \
  --export=ALL,GSRELOC_PACK="$pack" "$@" "$self" "$plan" "$shards" "$out")
merge=$(sbatch --parsable --dependency="afterok:${array%%;*}" --output="$shards/merge.log" \
  --job-name=gsreloc-pack-merge --export=ALL,GSRELOC_PACK="$pack",GSRELOC_PACK_STEP=merge \
  "$@" "$self" "$plan" "$shards" "$out")
echo "array ${array%%;*} ($jobs tasks), merge $merge after it"
