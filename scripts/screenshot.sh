#!/usr/bin/env bash
# Render a recording in the rerun viewer itself and save a screenshot (issue 23):
# the viewer's own `--screenshot-to`, under a virtual X display (Xvfb) with Mesa's
# software Vulkan (llvmpipe), so the picture is what a user opening the file sees.
#
#   scripts/screenshot.sh [RECORDING] [OUT.png] [WIDTHxHEIGHT]
#
# Defaults: out/demo/recording.rrd (made first with scripts/demo.sh when missing),
# docs/viewer.png, 1600x1000 logical points. Needs the Debian packages xvfb and
# mesa-vulkan-drivers (installed with apt-get when missing and running as root).
# URBANMODEL_SCREENSHOT_DEMO_ARGS passes options to the demo (e.g. "--points 200000").
source "$(dirname "${BASH_SOURCE[0]}")/_env.sh"
rec="${1:-$ROOT/out/demo/recording.rrd}"
png="${2:-$ROOT/docs/viewer.png}"
size="${3:-1600x1000}"

if [ ! -f "$rec" ]; then
    if [ "$#" -ge 1 ]; then
        echo "screenshot: $rec does not exist" >&2
        exit 2
    fi
    # shellcheck disable=SC2086
    bash "$ROOT/scripts/demo.sh" --no-progress ${URBANMODEL_SCREENSHOT_DEMO_ARGS:-}
fi
viewer="$VENV/bin/rerun"
if [ ! -x "$viewer" ]; then
    ensure_env ""
fi
[ -x "$viewer" ] || viewer="$(command -v rerun || true)"
if [ -z "$viewer" ]; then
    echo "screenshot: no rerun viewer (it comes with rerun-sdk in $VENV)" >&2
    exit 2
fi
if ! command -v xvfb-run > /dev/null || ! dpkg -s mesa-vulkan-drivers > /dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get > /dev/null; then
        apt-get update -qq && apt-get install -y -qq xvfb xauth mesa-vulkan-drivers > /dev/null
    else
        echo "screenshot: needs xvfb and mesa-vulkan-drivers (apt-get install xvfb mesa-vulkan-drivers)" >&2
        exit 2
    fi
fi
w="${size%x*}"
h="${size#*x}"
mkdir -p "$(dirname "$png")"
rm -f "$png"
# RUST_LOG=error: no start-up notices (software rasteriser, container) over the picture;
# the viewer draws at a pixel ratio of 2 under Xvfb, in the screen's top-left corner;
# a screen three times the window keeps the pointer (at its centre) off the window
export RUST_LOG=error
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
timeout 300 xvfb-run -a -s "-screen 0 $((3 * w))x$((3 * h))x24" \
    "$viewer" "$rec" --window-size "$size" --screenshot-to "$png" > /dev/null
if [ ! -s "$png" ]; then
    echo "screenshot: the viewer wrote no $png" >&2
    exit 1
fi
# the viewer's pixels are twice the window's points: back to the window's size
"$VENV/bin/python" - "$png" "$w" "$h" << 'EOF'
import sys

import cv2

path, w, h = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
img = cv2.imread(path, cv2.IMREAD_COLOR)
if img.shape[1] > w:
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
cv2.imwrite(path, img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
EOF
echo "screenshot: $png ($(stat -c %s "$png") bytes) of $rec"
