"""Render the Rerun viewer on a flight log to a PNG, headless, so a change to the blueprint can be looked at.

    python tools/render_replay.py RUN_DIR_OR_RRD [--out shot.png] [--at SECONDS | --at capture] [--size 1600x1000]

Needs a Vulkan driver: on a machine without a GPU, Mesa's software one (Debian/Ubuntu:
`apt-get install -y mesa-vulkan-drivers`; `tools/screenshot_replay.sh` also installs Xvfb for the
viewer's plain `--screenshot-to`). The viewer runs with `--headless` and is driven through
`rerun.experimental.ViewerClient`: open every segment of the run, move the time cursor (default: the
middle of the first capture, where the camera sees markers and the CSI panels are filled), screenshot.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from collector.flightlog import TIMELINE, segments  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _first_capture_s(files: list[Path]) -> float | None:
    """Flight time of the first "captured point" event (the capture's end): a moment with markers in view."""
    from rerun.chunk import RrdReader

    for chunk in RrdReader(files[0]).stream().filter(content="/log/events", is_static=False):
        batch = chunk.to_record_batch()
        texts = [c for c in batch.schema.names if c.endswith(":text")]
        if not texts:
            continue
        for t, text in zip(batch.column(TIMELINE), batch.column(texts[0]), strict=True):
            if str(text.as_py()[0]).startswith("captured point"):
                return t.value / 1e9
    return None


def render(files: list[Path], out: Path, at: float | None, size: str = "1600x1000", settle_s: float = 3.0) -> Path:
    from rerun.experimental import ViewerClient

    exe = Path(sys.executable).with_name("rerun")
    port = _free_port()
    env = dict(os.environ, XDG_RUNTIME_DIR=os.environ.get("XDG_RUNTIME_DIR", tempfile.gettempdir()))
    viewer = subprocess.Popen([str(exe if exe.exists() else "rerun"), "--headless", "--window-size", size,
                               "--port", str(port), "--hide-welcome-screen"],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        client, deadline = None, time.monotonic() + 30
        while client is None:
            try:
                client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                client.get_state()
            except Exception:  # noqa: BLE001 - not listening yet
                client = None
                if viewer.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("the viewer did not start: " + viewer.stderr.read().decode()[-2000:]) from None
                time.sleep(0.3)
        client.open([str(p.resolve()) for p in files])
        time.sleep(settle_s)  # let it load and lay out
        if at is not None:
            client.set_time(TIMELINE, duration=at, play_state="paused")
        else:
            client.set_time(TIMELINE, play_state="paused")
        time.sleep(settle_s)  # the panels fill in after the seek
        out.parent.mkdir(parents=True, exist_ok=True)
        client.save_screenshot(str(out.resolve()))
        return out
    finally:
        viewer.terminate()
        try:
            viewer.wait(10)
        except subprocess.TimeoutExpired:
            viewer.kill()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("path", type=Path, help="a run folder (all its segments) or one .rrd file")
    ap.add_argument("--out", type=Path, default=Path("replay.png"))
    ap.add_argument("--at", default="capture", help="flight time in seconds, or 'capture' (default)")
    ap.add_argument("--size", default="1600x1000", help="window size in points, e.g. 1600x1000")
    args = ap.parse_args(argv)
    files = [args.path] if args.path.suffix == ".rrd" else segments(args.path)
    if not files:
        print(f"no flight log under {args.path}", file=sys.stderr)
        return 1
    at = _first_capture_s(files) if args.at == "capture" else float(args.at)
    render(files, args.out, at, args.size)
    print(f"{args.out} ({', '.join(p.name for p in files)} at {TIMELINE} = {at if at is not None else 'start'} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
