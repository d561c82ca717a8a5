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
# The binary scripts/demo.sh builds, without Rerun and TLS (orchestrator's `viz` and `tls` off).
timed "clippy without viz" cargo clippy --locked -p blendlab-orchestrator --no-default-features --lib --bins -- -D warnings
# cargo-nextest (installed by setup.sh): each test in a process of its own, with the time limit
# of .config/nextest.toml, so that a hung test fails by name within minutes.
nextest=(.fixtures/tools/cargo-nextest nextest)
build_tests() { "${nextest[@]}" list --locked --workspace >/dev/null; }
timed "build tests" build_tests
# One test slot more than the cores: the tests that fly stations in real time or wait out a
# timeout with the cores idle; the whole-study tests still take every slot (.config/nextest.toml).
timed "tests" "${nextest[@]}" run --locked --workspace --no-tests=fail --test-threads "$(( $(nproc) + 1 ))"
