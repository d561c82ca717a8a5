#!/usr/bin/env bash
# The main job on embedded defaults. Until the simulated study demo lands, that is
# `blendlab doctor`, `blendlab smoke` (one real run of every dependency), the lander's heuristic
# pilot over 20 seeded episodes, the committed hover autopilot from reset and hand-over states,
# the real emotion model on the fixture faces, and the synthetic subjects' baselines.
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
run_blendlab "$blendlab" autopilot eval --episodes 20 --steps-per-run 2000 --seed 0
run_blendlab "$blendlab" perceive --source "images:$repo/.fixtures/faces"
run_blendlab "$blendlab" subjects baselines --trials 10 --seed 0
