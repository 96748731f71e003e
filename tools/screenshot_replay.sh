#!/usr/bin/env bash
# Screenshot the Rerun viewer on a flight log, on a machine without a display or GPU.
#
#   tools/screenshot_replay.sh RUN_DIR [OUT.png] [SECONDS|capture]    # the viewer at that flight time
#   XVFB=1 tools/screenshot_replay.sh RUN_DIR [OUT.png]               # plain `rerun --screenshot-to` under Xvfb
#
# Needs a Vulkan driver; without a GPU, Mesa's software one (lavapipe). On Debian/Ubuntu, as root:
#   apt-get install -y mesa-vulkan-drivers xvfb xauth
# (INSTALL=1 does that first). The default path drives a headless viewer through
# rerun.experimental.ViewerClient (tools/render_replay.py) so it can move the time cursor to the first
# capture, where the camera sees markers; `--screenshot-to` alone shots the viewer as it opens (t = 0,
# drone still on its pad).
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
run="${1:?usage: $0 RUN_DIR [OUT.png] [SECONDS|capture]}"
out="${2:-replay.png}"
at="${3:-capture}"
py="${PY:-$here/.venv/bin/python}"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"

if [[ "${INSTALL:-0}" == 1 ]]; then
  apt-get update -qq && apt-get install -y -qq mesa-vulkan-drivers xvfb xauth
fi

if [[ "${XVFB:-0}" == 1 ]]; then
  files=("$run"/flight*.rrd)
  xvfb-run -a -s "-screen 0 1600x1000x24" "$(dirname "$py")/rerun" --window-size 1600x1000 \
    --screenshot-to "$out" "${files[@]}" >/dev/null 2>&1
  echo "$out"
else
  PYTHONPATH="$here${PYTHONPATH:+:$PYTHONPATH}" "$py" "$here/tools/render_replay.py" "$run" --out "$out" --at "$at"
fi
