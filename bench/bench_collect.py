"""Collection benchmark: the whole 5x5 mission in the simulator, vision in the loop, `make collect` defaults.

Prints wall time, CPU time (user + sys of every process of the run), simulated flight time and the ratio
(target: >= 40x real time, under 3 minutes), the share of flight time spent capturing (target >= 0.75), tour
cost against its lower bound (target within 5 %), the pose-estimate (label) error against the simulator's
truth, frames lost, the machine's load average, and with py-spy the share of CPU samples per component
(vision, sensors, Rerun, control, ...; bench/profile_components.py). `--old DIR` runs a checkout of another
commit first, in the same way, so both sets of figures come from one run on one machine.

    python bench/bench_collect.py [--grid grids/5x5.yaml] [--no-rerun] [--old /tmp/old] [--py-spy PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from profile_components import components  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RUNNER = ("import json, sys, time; from pathlib import Path; from collector.collect import CollectOptions, collect; "
          "t0 = time.perf_counter(); r = collect(CollectOptions(grid=Path(sys.argv[1]), out=Path(sys.argv[2]), "
          "progress=False, rerun=sys.argv[3] == '1')); "
          "print('BENCH ' + json.dumps({'wall': time.perf_counter() - t0, 'summary': r.summary}))")  # one line:
# py-spy's raw profile names each process by its command line, one record per line

def run_one(checkout: Path, grid: Path, rerun: bool, py_spy: str | None, rate: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-c", RUNNER, str(grid), tmp, "1" if rerun else "0"]
        raw = Path(tmp) / "profile.raw"
        if py_spy:
            cmd = [py_spy, "record", "-r", str(rate), "--threads", "--subprocesses", "--nonblocking", "--format",
                   "raw", "-o", str(raw), "--", *cmd]
        env = {**os.environ, "PYTHONPATH": str(checkout), "MPLBACKEND": "Agg"}
        load0, use0 = os.getloadavg(), resource.getrusage(resource.RUSAGE_CHILDREN)
        out = subprocess.run(cmd, cwd=checkout, env=env, capture_output=True, text=True, check=False)
        load1, use1 = os.getloadavg(), resource.getrusage(resource.RUSAGE_CHILDREN)
        line = next((x for x in out.stdout.splitlines() if x.startswith("BENCH ")), None)
        if line is None:
            raise SystemExit(f"collect in {checkout} failed:\n{out.stderr[-3000:]}")
        result = json.loads(line[6:])
        result["load"] = (load0[0], load1[0])
        # CPU seconds of the run and every process it waited for (the sensors' process; py-spy too, if on)
        result["cpu"] = (use1.ru_utime - use0.ru_utime, use1.ru_stime - use0.ru_stime)
        result["profile"] = components(raw) if py_spy and raw.exists() else None
        if os.environ.get("BENCH_KEEP_PROFILE") and raw.exists():
            shutil.copy(raw, os.environ["BENCH_KEEP_PROFILE"] + f".{checkout.name}.raw")
        return result


def report(name: str, grid: Path, r: dict, rate: int) -> None:
    s, wall = r["summary"], r["wall"]
    frames = sum(s["frames_per_sensor"].values())
    lost = sum(s["lost_per_sensor"].values())
    flight, share = s["flight_time_s"], s["capture_time_s"] / max(s["flight_time_s"], 1e-9)
    ratio = s["tour_cost_s"] / max(s["tour_lower_bound_s"], 1e-9)
    print(f"{name}: collect {grid.name}: {s['points_done']} point-heights, {frames} frames; "
          f"load average {r['load'][0]:.1f} before, {r['load'][1]:.1f} after (1 min, {os.cpu_count()} CPUs)")
    print(f"  wall time                 {wall:8.1f} s   (target < 180 s for 5x5)")
    print(f"  simulated flight time     {flight:8.1f} s   -> {flight / wall:.1f}x real time (target >= 40x)")
    user, system = r["cpu"]
    print(f"  CPU time (user + sys)     {user + system:8.1f} s   ({user:.1f} + {system:.1f}; all processes of the run"
          f"{', py-spy included' if r['profile'] is not None else ''}: {(user + system) / wall:.2f} cores busy)")
    print(f"  share capturing           {share:8.3f}     (target >= 0.75)")
    print(f"  tour cost / lower bound   {s['tour_cost_s']:.0f} s / {s['tour_lower_bound_s']:.0f} s = "
          f"{ratio:.4f} (target <= 1.05); length {s['tour_length_m']} m")
    print(f"  label error x-y           median {100 * s['label_error_xy_median_m']:.2f} cm, "
          f"p95 {100 * s['label_error_xy_p95_m']:.2f} cm; z median {100 * s['label_error_z_median_m']:.2f} cm")
    print(f"  frames lost               {lost} of {frames + lost} ({100 * lost / max(frames + lost, 1):.2f} %), "
          f"re-captures {s['recaptures']}, missing sensor-points {s['missing_sensor_points']}")
    if r["profile"] is not None:
        counts, total = r["profile"]
        print(f"  busy thread time per component (py-spy, {rate}/s, all threads and processes: {total / rate:.0f} s):")
        for comp, n in counts.most_common():
            if not comp.startswith("idle"):
                print(f"    {comp:40s} {100 * n / max(total, 1):5.1f} %  {n / rate:7.1f} s")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--grid", type=Path, default=ROOT / "grids" / "5x5.yaml")
    ap.add_argument("--no-rerun", action="store_true")
    ap.add_argument("--old", type=Path, help="a checkout of the commit to compare with (run first)")
    ap.add_argument("--py-spy", default=shutil.which("py-spy"), help="py-spy for the per-component profile")
    ap.add_argument("--rate", type=int, default=20, help="py-spy samples per second")
    args = ap.parse_args()
    grid = args.grid.resolve()
    runs = [("old", args.old.resolve())] if args.old else []
    for name, checkout in [*runs, ("new", ROOT)]:
        result = run_one(checkout, grid, not args.no_rerun, args.py_spy, args.rate)
        report(f"{name} ({checkout})", grid, result, args.rate)


if __name__ == "__main__":
    main()
