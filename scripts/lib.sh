# Sourced by the README's scripts.

command -v cargo >/dev/null 2>&1 || { echo "error: cargo is not on PATH; install the Rust toolchain first" >&2; exit 1; }

timed() { # timed NAME COMMAND...: run a step and say how long it took
  local name=$1; shift
  local start=$SECONDS
  printf '==> %s\n' "$name"
  "$@"
  printf '    %s: %ss\n' "$name" $((SECONDS - start))
}

cargo_target_dir() {
  cargo metadata --format-version 1 --no-deps 2>/dev/null \
    | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])'
}

run_blendlab() { # the loader's exit status 127 means libtorch was not found
  local status=0
  "$@" || status=$?
  if [ $status = 127 ]; then
    echo "error: $1 could not load libtorch; run scripts/setup.sh, then rebuild" >&2
  fi
  return $status
}
