#!/usr/bin/env bash
# The main job on embedded defaults. Until the simulated study demo lands, that is
# `blendlab doctor`, `blendlab smoke` (one real run of every dependency) and the lander's
# heuristic pilot over 20 seeded episodes.
# Installs whatever is missing first (scripts/setup.sh); safe to run again.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
source scripts/lib.sh

bash scripts/setup.sh
timed "build blendlab" cargo build --locked --bin blendlab
blendlab=$(cargo_target_dir)/debug/blendlab
run_blendlab "$blendlab" doctor
run_blendlab "$blendlab" smoke "$@"
run_blendlab "$blendlab" lander eval --policy heuristic --episodes 20 --seed 0
