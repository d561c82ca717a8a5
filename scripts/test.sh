#!/usr/bin/env bash
# The test suite: installs whatever is missing first (scripts/setup.sh), then formatting,
# lints and every test of the workspace. `.ci/run` runs exactly this.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
source scripts/lib.sh

bash scripts/setup.sh
timed "rustfmt" cargo fmt --all -- --check
timed "clippy" cargo clippy --locked --workspace --all-targets -- -D warnings
timed "build tests" cargo test --locked --workspace --no-run
timed "tests" cargo test --locked --workspace
