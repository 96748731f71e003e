"""Split a py-spy raw profile (`py-spy record --threads --format raw`) of a collect run into components.

    py-spy record -r 50 --threads --format raw -o prof.raw -- python bench/bench_collect.py
    python bench/profile_components.py prof.raw

Each sample (every thread that was not idle) goes to the first component whose pattern appears in its stack,
innermost frame first: so time spent in OpenCV's detector called from the mission counts as vision, time in
`rr.log` called from the flight log as Rerun.
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

RULES = (  # (component, substrings of a frame's "function (file:line)")
    ("vision: render", ("sim/camera.py",)),
    ("vision: detect + pose", ("collector/vision.py",)),
    ("Rerun", ("rerun/", "rerun_bindings", "flightlog")),
    ("sensors: simulated world", ("sim/world.py", "sim/channel.py", "sim/agc.py", "sim/sensors.py")),
    ("sensors: sim sensor send", ("sensors/server.py", "csi/write.py")),
    ("sensors: process peer (pose rows, pipe)", ("sim/sensorproc.py",)),
    ("sensors: host receive + parse", ("sensors/client.py", "csi/parse.py", "csi/radar_fast.py")),
    ("drone physics", ("sim/drone.py", "sim/airframe.py", "sim/pose_history.py")),
    ("recording (parquet, labels)", ("collector/recording/", "collector/labels.py")),
    ("control (mission, PID, guard, planner)", ("collector/mission/", "collector/control.py",
                                                "collector/safety.py", "collector/planner/")),
    ("clock barrier", ("collector/clock.py",)),
    ("start-up (imports, grid)", ("_find_and_load", "collector/grid.py", "collector/grid_file.py")),
)


IDLE_LEAVES = ("_serve (", "_receive (", "wait_until (", "wait (", "_barrier (", "_recv (", "_recv_bytes (", "recv (",
               "poll (", "_poll (", "select (")  # blocked in recvfrom, a pipe, a wait


def classify(stack: list[str]) -> str:
    if stack and stack[-1].startswith(IDLE_LEAVES):
        return "idle (blocked in a socket or a wait)"
    for frame in reversed(stack):  # innermost first
        for name, needles in RULES:
            if any(n in frame for n in needles):
                return name
    return "other"


def components(path: Path) -> tuple[Counter, int]:
    counts: Counter = Counter()
    total = 0
    for line in path.read_text().splitlines():
        head, _, n = line.rpartition(" ")
        if not n.isdigit():
            continue
        frames = head.split(";")[1:]  # the first entry names the thread
        name = classify(frames)
        counts[name] += int(n)
        total += int(n) if not name.startswith("idle") else 0
    return counts, total


def main(argv: list[str]) -> int:
    for arg in argv:
        counts, total = components(Path(arg))
        print(f"{arg}: {total} samples (non-idle thread samples, all threads)")
        for name, n in counts.most_common():
            print(f"  {name:40s} {100 * n / max(total, 1):5.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
