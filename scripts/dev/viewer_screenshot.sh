#!/usr/bin/env bash
# The README's viewer screenshot: a recording opened in the Rerun viewer on an Xvfb of its own,
# rendered with Mesa's software Vulkan (`apt-get install mesa-vulkan-drivers x11-apps`), the
# screen captured with xwd and converted to PNG by xwd_to_png.py (no ImageMagick needed).
#
#   scripts/dev/viewer_screenshot.sh runs/paper-fog/paper-fog.rrd docs/viewer-demo.png [wait_s]
set -euo pipefail
rrd=$1
out=$2
wait_s=${3:-40}
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
display=:$((90 + RANDOM % 100))
Xvfb "$display" -screen 0 1600x1000x24 -nolisten tcp &
xvfb=$!
trap 'kill $viewer $xvfb 2>/dev/null || true' EXIT
for _ in $(seq 50); do xdpyinfo -display "$display" >/dev/null 2>&1 && break; sleep 0.1; done
DISPLAY=$display WGPU_BACKEND=vulkan "$repo/.fixtures/tools/rerun" "$rrd" >/dev/null 2>&1 &
viewer=$!
sleep "$wait_s"
xwd -root -silent -display "$display" > "$out.xwd"
python3 "$repo/scripts/dev/xwd_to_png.py" "$out.xwd" "$out"
rm -f "$out.xwd"
echo "$out"
