"""`make bench`: every benchmark in turn; each prints its own measured figures and ratios."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ORDER = ["bench_parser.py", "bench_import.py", "bench_world.py", "bench_vision.py", "bench_planner.py",
         "bench_train.py", "bench_live.py", "bench_collect.py"]


def main() -> int:
    failed = []
    for name in ORDER:
        path = HERE / name
        if not path.exists():
            continue
        print(f"\n=== {name} ===", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call([sys.executable, str(path)] + sys.argv[1:], cwd=HERE.parent)
        print(f"--- {name}: {time.perf_counter() - t0:.0f} s{'' if rc == 0 else f', exit {rc}'}", flush=True)
        if rc:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
