#!/usr/bin/env bash
# A headless screenshot of a recording in the Rerun viewer (the README's viewer image): the
# viewer on an Xvfb of its own, rendered with Mesa's software Vulkan (`apt-get install
# mesa-vulkan-drivers`), saved by the viewer itself (`--screenshot-to`). The viewer takes it as
# soon as it has drawn, so a small recording (a short study with --viz) shows its data best;
# xwd of the window gives black frames under llvmpipe.
#
#   scripts/dev/viewer_screenshot.sh RECORDING.rrd OUT.png [WIDTHxHEIGHT]
set -euo pipefail
rrd=$1
out=$2
size=${3:-1600x1000}
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
display=:$((90 + RANDOM % 100))
Xvfb "$display" -screen 0 "${size}x24" -nolisten tcp &
xvfb=$!
trap 'kill $xvfb 2>/dev/null || true' EXIT
for _ in $(seq 50); do xdpyinfo -display "$display" >/dev/null 2>&1 && break; sleep 0.1; done
# The pointer starts mid-screen, where the viewer would draw its hover tooltip into the shot.
DISPLAY=$display xdotool mousemove 0 0 || true
# A port of its own, so that a viewer already running elsewhere is not handed the recording.
# RUST_LOG=error: no start-up notices (container, software renderer) drawn over the views.
DISPLAY=$display XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp} RUST_LOG=error "$repo/.fixtures/tools/rerun" --port $((20000 + RANDOM % 20000)) \
  "$rrd" --window-size "$size" --screenshot-to "$out" >/dev/null 2>&1 || test -s "$out"
echo "$out"
