"""What the flight log (flight.rrd) costs a simulated mission: the same seeded grid with Rerun on and off.

Prints, per run and as medians: wall time, process CPU time (all threads, Rerun's own included), and
the time the control thread spends inside `collector.flightlog` (cProfile, main thread only). The Rerun
share is (on - off) / on for wall and CPU. On a loaded machine repeat (--repeat) and compare medians.
To compare with older code, run it with PYTHONPATH pointing at that checkout.

    python bench/bench_flightlog.py [--grid grids/quick.yaml] [--repeat 3] [--seed 3]
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import statistics
import tempfile
import time
from pathlib import Path

import collector
from collector.collect import CollectOptions, collect

ROOT = Path(__file__).resolve().parents[1]


def one(grid: Path, rerun: bool, seed: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        pr = cProfile.Profile()
        cpu0, t0 = os.times(), time.perf_counter()
        pr.enable()
        r = collect(CollectOptions(grid=grid, out=Path(tmp), progress=False, rerun=rerun, seed=seed))
        pr.disable()
        wall, cpu1 = time.perf_counter() - t0, os.times()
        in_log = sum(ct for (f, _, _), (_, _, _, ct, callers) in pstats.Stats(pr).stats.items()
                     if "collector/flightlog" in f and not any("collector/flightlog" in c[0] for c in callers))
        size = sum(p.stat().st_size for p in Path(tmp).glob("*/flight*.rrd"))
    return {"wall": wall, "cpu": (cpu1.user + cpu1.system) - (cpu0.user + cpu0.system), "in_log": in_log,
            "flight": r.summary["flight_time_s"], "rrd_mb": size / 1e6}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--grid", type=Path, default=ROOT / "grids" / "quick.yaml")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    print(f"code: {Path(collector.__file__).parent}; grid {args.grid.name}; load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores (cProfile on: absolute times are inflated)")
    runs: dict[bool, list[dict]] = {True: [], False: []}
    for i in range(args.repeat):
        for rerun in (True, False):  # interleaved, so load drifts hit both alike
            m = one(args.grid, rerun, args.seed)
            runs[rerun].append(m)
            print(f"  run {i + 1} rerun={'on ' if rerun else 'off'}: wall {m['wall']:7.2f} s, cpu {m['cpu']:7.2f} s, "
                  f"control thread in flightlog {m['in_log']:6.2f} s, flight {m['flight']:.0f} s, "
                  f"rrd {m['rrd_mb']:.1f} MB")
    med = {k: {f: statistics.median(m[f] for m in v) for f in ("wall", "cpu", "in_log")} for k, v in runs.items()}
    on, off = med[True], med[False]
    print(f"median: wall on {on['wall']:.2f} s / off {off['wall']:.2f} s -> Rerun share of wall "
          f"{100 * (on['wall'] - off['wall']) / on['wall']:.1f} %; "
          f"CPU share {100 * (on['cpu'] - off['cpu']) / on['cpu']:.1f} %; "
          f"control thread inside the flight log {100 * on['in_log'] / on['wall']:.1f} % of wall")


if __name__ == "__main__":
    main()
