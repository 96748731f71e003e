"""Lab-scale import: `python bench/bench_import.py` (prints figures; not a test).

Builds a session of 605 positions (11 x 11 x 5) x 3 sensors in the desktop tool's format with the tests'
helper (tests/_esp_logs.py; not timed), then times `import_session` of its manifest into a new run, and
reports wall and process CPU time, positions/s and frames/s. `--frames` per file (default 50: one second
at 50 Hz). The machine may be shared: the CPU time is the figure to compare.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from _esp_logs import write_session  # noqa: E402

from localization.import_esp import import_session, read_manifest  # noqa: E402
from localization.importers import imported_summary  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50, help="frames per file (default 50)")
    ap.add_argument("--nx", type=int, default=11)
    ap.add_argument("--ny", type=int, default=11)
    ap.add_argument("--nz", type=int, default=5)
    args, _ = ap.parse_known_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        xs = [round(0.3 + 0.3 * i, 4) for i in range(args.nx)]
        ys = [round(0.3 + 0.3 * i, 4) for i in range(args.ny)]
        zs = [round(0.75 + 0.3 * i, 4) for i in range(args.nz)]
        manifest = write_session(tmp / "logs", xs, ys, zs, frames=args.frames)
        made = time.perf_counter() - t
        entries = read_manifest(manifest)
        t, c = time.perf_counter(), time.process_time()
        run = import_session(entries, tmp / "run")
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        summary = imported_summary(run)
        frames = sum(sum(v.values()) for v in summary.values())
        print(f"session: {len(summary)} positions x 3 sensors, {len(entries)} files, {frames:,} frames "
              f"(made in {made:.1f} s, not timed)")
        print(f"import_session: {wall:.1f} s wall, {cpu:.1f} s process CPU; {len(summary) / wall:.0f} positions/s, "
              f"{frames / wall:,.0f} frames/s (wall)")


if __name__ == "__main__":
    main()
