#!/usr/bin/env bash
# The test command: installs what is missing, then builds and runs every test of the
# workspace on lavapipe (Mesa's CPU Vulkan) with the validation layers on, and checks that
# the GPU-only build (no OpenCV, no ONNX Runtime) still compiles, and bakes a map as a
# Slurm job array. Prints its wall time.
set -euo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
bash tools/setup.sh >/dev/null
cargo fmt --all -- --check
cargo clippy --workspace --all-targets --quiet -- -D warnings
# The build carried to a machine that has a GPU driver and nothing else.
cargo check --no-default-features --all-targets --quiet
cargo test --workspace
# The sharded bake as a Slurm job array on a one-node Slurm (installed where missing).
PROFILE=debug bash tools/slurm/test.sh
echo "tools/test.sh: passed in $(( $(date +%s) - start )) s"
