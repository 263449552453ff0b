#!/usr/bin/env bash
# The test command: installs what is missing, then builds and runs every test of the
# workspace on lavapipe (Mesa's CPU Vulkan) with the validation layers on.
set -euo pipefail
cd "$(dirname "$0")/.."
ORT_DYLIB_PATH="$(bash tools/setup.sh)"
export ORT_DYLIB_PATH
cargo fmt --all -- --check
cargo clippy --workspace --all-targets --quiet -- -D warnings
cargo test --workspace
