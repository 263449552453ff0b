#!/usr/bin/env bash
# The sharded bake under a real Slurm: installs a one-node Slurm from Debian's packages
# (slurm-wlm, munge) where it is missing, starts it, bakes the synthetic small preset once
# in one process and once as a job array (tools/slurm/pack.sbatch: a task per job, merge
# after them), checks the two maps against each other (`gsreloc-pack compare`), prints the
# tasks' times and stops Slurm. Run from the repository: bash tools/slurm/test.sh [WORKDIR]
# (PROFILE=debug uses the debug build, as tools/test.sh does after its tests).
set -euo pipefail
cd "$(dirname "$0")/../.."
# A folder of its own is removed after a pass (48 MB of maps) and kept after a failure.
own_work=$([[ -z ${1:-} ]] && echo 1 || true)
work=${1:-$(mktemp -d /tmp/gsreloc-slurm.XXXXXX)}
mkdir -p "$work"
work=$(realpath "$work")

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  echo "installing slurm-wlm and munge"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >/dev/null
fi
profile=${PROFILE:-release}
if [[ $profile == release ]]; then
  cargo build --release -q -p gsreloc-pack -p gsreloc-synth
else
  cargo build -q -p gsreloc-pack -p gsreloc-synth
fi
bin=$PWD/target/$profile

# A one-node cluster whose state lives in $work; root runs it, as root runs this machine.
state=$work/slurm
mkdir -p "$state/ctld" "$state/slurmd"
host=$(hostname -s)
export SLURM_CONF=$state/slurm.conf
cat > "$SLURM_CONF" <<CONF
ClusterName=gsreloc-test
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
MpiDefault=none
ReturnToService=2
StateSaveLocation=$state/ctld
SlurmdSpoolDir=$state/slurmd
SlurmctldPidFile=$state/slurmctld.pid
SlurmdPidFile=$state/slurmd.pid
SlurmctldLogFile=$state/slurmctld.log
SlurmdLogFile=$state/slurmd.log
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
NodeName=$host NodeAddr=127.0.0.1 CPUs=$(nproc) State=UNKNOWN
PartitionName=test Nodes=ALL Default=YES MaxTime=INFINITE State=UP
CONF

stop() {
  local rc=$?
  scontrol shutdown >/dev/null 2>&1 || true
  sleep 1
  for p in "$state/slurmctld.pid" "$state/slurmd.pid"; do
    [[ -f $p ]] && kill "$(cat "$p")" 2>/dev/null || true
  done
  [[ -n "${munge_pid:-}" ]] && kill "$munge_pid" 2>/dev/null || true
  if [[ $rc -eq 0 && -n $own_work ]]; then
    rm -rf "$work"
  elif [[ $rc -ne 0 ]]; then
    echo "slurm test: its files are kept in $work"
  fi
}
trap stop EXIT

mkdir -p /run/munge "$state/munge"
[[ -f /etc/munge/munge.key ]] || mungekey --create --keyfile=/etc/munge/munge.key
munged --force --socket="$state/munge/munge.socket" --pid-file="$state/munge/munged.pid" \
  --log-file="$state/munge/munged.log" --seed-file="$state/munge/munged.seed"
munge_pid=$(cat "$state/munge/munged.pid")
# Slurm's plugin finds munge's socket here.
echo "AuthInfo=socket=$state/munge/munge.socket" >> "$SLURM_CONF"
slurmctld -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF"
for _ in $(seq 60); do
  sinfo -h -o %T 2>/dev/null | grep -q idle && break
  sleep 1
done
sinfo -h -o %T | grep -q idle || { echo "Slurm's node did not come up"; tail "$state"/*.log; exit 1; }
echo "Slurm up: $(sinfo -h -o '%P %D nodes %c CPUs %T')"

data=$work/small
[[ -f $data/gsreloc_dataset.toml ]] || "$bin/gsreloc-synth" --preset small --out "$data" >/dev/null
bake=(--dataset "$data" --voxel 0.15 --train-downsample 4 --iterations 30 --submap-length 20 --overlap 4)
echo "the one-process bake"
"$bin/gsreloc-pack" "${bake[@]}" --out "$work/whole" > "$work/whole.log" 2>&1
"$bin/gsreloc-pack" plan "${bake[@]}" --out "$work/plan.json"
rm -rf "$work/shards" "$work/merged"
ids=$(GSRELOC_PACK=$bin/gsreloc-pack bash tools/slurm/pack.sbatch "$work/plan.json" "$work/shards" "$work/merged")
echo "$ids"
merge=${ids##* merge }
merge=${merge%% *}
for _ in $(seq 600); do
  s=$(scontrol show job "$merge" -o 2>/dev/null | grep -o 'JobState=[A-Z_]*' || echo JobState=GONE)
  case $s in
    JobState=COMPLETED) break ;;
    JobState=PENDING|JobState=RUNNING|JobState=CONFIGURING|JobState=COMPLETING) sleep 1 ;;
    *) echo "merge job $merge: $s"; tail -n 20 "$work"/shards/*.log; exit 1 ;;
  esac
done
[[ $s == JobState=COMPLETED ]] || { echo "merge job $merge did not finish: $s"; exit 1; }
echo "the array's tasks:"
for log in "$work"/shards/[0-9]*.log; do grep -h "^job " "$log" | sed 's/^/  /'; done
grep -h "held-out frames: PSNR" "$work/shards/merge.log" "$work/whole.log" | sed 's/^/  /'
"$bin/gsreloc-pack" compare "$work/whole" "$work/merged"
echo "slurm test: passed"
