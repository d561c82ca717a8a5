#!/usr/bin/env bash
# The main job on embedded defaults: `blendlab doctor` (is this machine ready?), then
# `blendlab demo`, the paper's protocol (studies/paper.toml, built into the binary) with every
# shipped synthetic subject, learner and stations over in-process Zenoh; it prints the settings
# it used and, per subject, Table 1 beside the oracle, always-human and always-autopilot
# baselines. Extra arguments go to `blendlab demo` (e.g. `--json`, `--out DIR`).
# Installs whatever is missing first (scripts/setup.sh); safe to run again.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
source scripts/lib.sh
# Set-up, build and doctor report on stderr: stdout is the demo's alone, so that `--json` gives
# one JSON object a script can read.
exec 3>&1 1>&2

bash scripts/setup.sh
# The demo records nothing unless given --viz and opens no network link: without --viz, the
# binary is built without Rerun and TLS (orchestrator's `viz` and `tls` features), a third less
# to compile on a fresh machine. The numbers are the same either way.
features=(--no-default-features)
for arg in "$@"; do
  case $arg in --viz*) features=() ;; esac
done
timed "build blendlab" cargo build --locked -p blendlab-orchestrator --bin blendlab "${features[@]}"
blendlab=$(cargo_target_dir)/debug/blendlab
run_blendlab "$blendlab" doctor
run_blendlab "$blendlab" demo "$@" 1>&3
