"""Flight-log segments of a run, and `make replay`: open every segment of the newest run in the viewer.

A run flown in one go has `flight.rrd`; each resume adds `flight.2.rrd`, `flight.3.rrd`... with the same
recording id and a timeline that goes on where the previous segment ended, so opening all of them
shows the whole run as one recording.

    python -m collector.flightlog [RUN_DIR | RECORDINGS_DIR] [--print]
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import sys
from pathlib import Path

_SEGMENT = re.compile(r"^flight(?:\.(\d+))?\.rrd$")


def segment_number(path: Path) -> int:
    """1 for flight.rrd, n for flight.n.rrd (and 1 for any other name)."""
    m = _SEGMENT.match(Path(path).name)
    return int(m.group(1) or 1) if m else 1


def segments(run_dir: Path) -> list[Path]:
    """The flight-log files of a run in flight order (flight.rrd, flight.2.rrd, ..., flight.10.rrd)."""
    found = [(segment_number(p), p) for p in Path(run_dir).glob("flight*.rrd") if _SEGMENT.match(p.name)]
    return [p for _, p in sorted(found)]


def next_rrd_path(run_dir: Path) -> Path:
    existing = segments(run_dir)
    if not existing:
        return Path(run_dir) / "flight.rrd"
    return Path(run_dir) / f"flight.{segment_number(existing[-1]) + 1}.rrd"


def replay_command(run_dir: Path) -> str | None:
    """The shell command that opens the whole run, or None if the run has no flight log."""
    segs = segments(run_dir)
    return " ".join(["rerun", *(shlex.quote(str(p)) for p in segs)]) if segs else None


def newest_run(recordings: Path) -> Path | None:
    """The run under `recordings` whose flight log was written last (by file time, not folder name:
    `sim_s3/` sorts after dated runs, and folders without a flight log are skipped)."""
    best, best_t = None, -1.0
    for d in Path(recordings).iterdir() if Path(recordings).is_dir() else []:
        segs = segments(d) if d.is_dir() else []
        if segs:
            t = max(p.stat().st_mtime for p in segs)
            if t > best_t:
                best, best_t = d, t
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="replay", description="Open a run's flight log (all segments) in Rerun.")
    ap.add_argument("path", nargs="?", type=Path, default=Path("recordings"),
                    help="a run folder, or a folder of runs (default recordings/): its newest run with a flight log")
    ap.add_argument("--print", action="store_true", help="print the command instead of starting the viewer")
    args = ap.parse_args(argv)
    run = args.path if segments(args.path) else newest_run(args.path)
    if run is None:
        print(f"no flight log (flight.rrd) under {args.path}: fly one with `make quick` or `make collect` "
              "(without --no-rerun), or name a run: make replay RUN=recordings/<run>", file=sys.stderr)
        return 1
    segs = segments(run)
    print(f"replay: {run} ({len(segs)} segment{'s' if len(segs) > 1 else ''}: {', '.join(p.name for p in segs)})")
    if args.print:
        print(replay_command(run))
        return 0
    exe = shutil.which("rerun", path=os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")]))
    if exe is None:
        print("the rerun viewer is not installed: pip install rerun-sdk==0.41.0", file=sys.stderr)
        return 1
    os.execv(exe, [exe, *map(str, segs)])
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main())
