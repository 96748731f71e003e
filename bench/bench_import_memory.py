"""Peak memory of `localize import esp-csi` on one big log: `python bench/bench_import_memory.py` (prints figures).

Writes one log in the desktop tool's format (tests/_esp_logs.py; `--mb`, default 90 MB) and one `--scale` times
larger (default 3x), then runs `localize import esp-csi FILE --position 1,1,1 --sensor 1` on each in a fresh
process and reports its peak resident memory (the kernel's ru_maxrss of that child, from os.wait4), wall time,
and whether torch was imported. Bounded memory means the two peaks are about the same. Not a test: the
figures depend on the machine; memory does not depend on its load, the times do.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from _esp_logs import desktop_lines  # noqa: E402

from collector.csi.columns import HEADERS  # noqa: E402
from collector.csi.frame import ESP_RADAR  # noqa: E402

# The command, with a report of whether torch came in (printed by the child at exit).
_CHILD = ("import atexit, sys\n"
          "atexit.register(lambda: print('TORCH', 'torch' in sys.modules, file=sys.stderr))\n"
          "from localization.cli import main\n"
          "sys.exit(main(sys.argv[1:]))\n")


def write_log(path: Path, megabytes: float) -> int:
    """A log of about `megabytes` MB (frames 20 ms apart, one wall clock); returns its frame count."""
    block = desktop_lines(2000)
    per_line = sum(len(line) + 1 for line in block) / len(block)
    n = int(megabytes * 1e6 / per_line)
    with open(path, "w") as f:
        f.write(HEADERS[ESP_RADAR] + "\n")
        for start in range(0, n, 20_000):
            lines = desktop_lines(min(20_000, n - start), start_s=start * 0.02)
            f.write("\n".join(lines) + "\n")
    return n


def peak(argv: list[str]) -> tuple[float, float, int, str]:
    """(peak RSS in MB, wall seconds, exit code, stderr tail) of `localize ARGV` in a fresh process."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-c", _CHILD, *argv], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    err = p.stderr.read()
    _, status, usage = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    return usage.ru_maxrss / 1024, time.perf_counter() - t, p.returncode, err[-300:]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mb", type=float, default=90.0, help="size of the first log (default 90 MB)")
    ap.add_argument("--scale", type=float, default=3.0, help="the second log is this many times larger (default 3)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = peak(["import", "esp-csi", "--help"])
        print(f"interpreter + `localize import esp-csi --help`: peak {base[0]:.0f} MB RSS; "
              f"{base[3].strip().splitlines()[-1]}")
        for k, mb in enumerate((args.mb, args.mb * args.scale)):
            log = tmp / f"log{k}.csv"
            frames = write_log(log, mb)
            size = log.stat().st_size / 1e6
            rss, wall, code, err = peak(["import", "esp-csi", str(log), "--position", "1,1,1", "--sensor", "1",
                                         "--out", str(tmp / f"run{k}")])
            lines = err.strip().splitlines() or ["?"]
            torch = lines[-1] if code == 0 else " / ".join(lines[-2:])
            print(f"{size:6.0f} MB log, {frames:,} frames: peak {rss:6.0f} MB RSS ({rss / size:.2f}x the file), "
                  f"{wall:5.1f} s wall, exit {code}; {torch}")
            log.unlink()


if __name__ == "__main__":
    main()
