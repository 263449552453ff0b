#!/usr/bin/env bash
# Longer fuzz rounds: every target of tests/fuzz.rs for SECONDS each (default 60), printing
# the inputs tried and the failures per target (two tests at a time: the KITTI-360 and tile
# set tests run one round a file, so about SECONDS x 5 in all). Exits non-zero on a failure.
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-60}"
GSRELOC_FUZZ_SECONDS="$seconds" cargo test --release --test fuzz -- --nocapture 2>&1 |
    grep -E "^fuzz |^test |test result|panicked|failed"
