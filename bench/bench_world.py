"""Simulated CSI world: throughput and the calibration figure (docs/paper.md#real-data).

    .venv/bin/python bench/bench_world.py [--frames-per-point 10] [--seed 0]

Prints frames/s of the vectorised path (`CsiWorld.frames`) and the per-frame path (`CsiWorld.frame`),
the real-data statistics of section 11 measured on simulated raw amplitudes, and 1-NN fingerprinting
across sessions (train session 0, test session 1) with raw and gain-compensated amplitudes. The
compensation is the paper's absolute DAC (`localization.signal.compensate`): amplitude / 10^((agc + fft/4) / 20),
times a fixed reference gain (a constant: it does not change nearest-neighbour matching).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from collector.grid import Grid
from collector.grid_file import load_grid
from collector.sim.world import CsiWorld, WorldSettings
from localization.signal import compensate

ROOT = Path(__file__).resolve().parents[1]
HOVER_OFFSET_M = 0.003  # where the drone settles at each visit (per axis std)
HOVER_WOBBLE_M = 0.002  # frame-to-frame wobble around it
FIRST_VALID = 2  # subcarriers 0, 1 are the ones first_word_invalid spoils: fingerprints use the other 50


def throughput(grid: Grid, n: int = 100_000, n_single: int = 2_000) -> tuple[float, float]:
    world = CsiWorld(grid)
    rng = np.random.default_rng(0)
    lo, hi = np.array(grid.geofence.min), np.array(grid.geofence.max)
    # A smooth random walk, like a flight: the AGC loop sees realistic packet-to-packet changes.
    pos = np.clip((lo + hi) / 2 + np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0), lo, hi)
    times = np.arange(n) / 50.0
    sid = grid.room.sensors[0].id
    world.frames(sid, pos[:100], times[:100], rng)  # warm-up
    # CPU time of this process: the figure stays meaningful on a machine shared with other jobs.
    best = 0.0
    for _ in range(3):
        t0 = time.process_time()
        world.frames(sid, pos, times, rng)
        best = max(best, n / (time.process_time() - t0))
    t0 = time.process_time()
    for i in range(n_single):
        world.frame(sid, pos[i], times[i], i, rng)
    return best, n_single / (time.process_time() - t0)


def capture(grid: Grid, settings: WorldSettings, frames_per_point: int, rng: np.random.Generator) -> dict:
    """Hover at every target for `frames_per_point` packets per sensor, as a collection session does."""
    world = CsiWorld(grid, settings)
    targets = np.array([t.xyz for t in grid.targets()])
    k = frames_per_point
    pos = np.repeat(targets, k, axis=0)
    pos = pos + np.repeat(rng.normal(0, HOVER_OFFSET_M, targets.shape), k, axis=0)
    pos = pos + rng.normal(0, HOVER_WOBBLE_M, pos.shape)
    times = (np.repeat(np.arange(len(targets)) * 15.0, k) + np.tile(np.arange(k) / 50.0, len(targets)))
    raw, comp, lost = [], [], np.zeros(len(pos), bool)
    for sensor in grid.room.sensors:
        # One call per visit: the AGC loop has settled on the point before recording starts.
        visits = [world.frames(sensor.id, pos[i:i + k], times[i:i + k], rng) for i in range(0, len(pos), k)]
        out = {key: np.concatenate([v[key] for v in visits]) for key in ("csi", "agc_gain", "fft_gain", "lost")}
        amp = np.abs(out["csi"][:, FIRST_VALID:]).astype(np.float64)
        raw.append(amp)
        comp.append(compensate(amp, out["agc_gain"], out["fft_gain"], "absolute")[0])
        lost |= out["lost"]
    return {"raw": np.concatenate(raw, 1), "comp": np.concatenate(comp, 1), "lost": lost,
            "point": np.repeat(np.arange(len(targets)), k), "targets": targets}


def fingerprints(cap: dict, kind: str, average: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per-point median over its received frames, or every received frame: (features, labels)."""
    keep = ~cap["lost"]
    x, point = cap[kind][keep], cap["point"][keep]
    if not average:
        return x, cap["targets"][point]
    pts = np.unique(point)
    return np.stack([np.median(x[point == p], axis=0) for p in pts]), cap["targets"][pts]


def nn_error(train: tuple[np.ndarray, np.ndarray], test: tuple[np.ndarray, np.ndarray]) -> float:
    """Mean 3-D error of 1-NN on features standardised with the training statistics."""
    (xa, ya), (xb, yb) = train, test
    mu, sd = xa.mean(0), xa.std(0) + 1e-12
    a, b = (xa - mu) / sd, (xb - mu) / sd
    d2 = (b * b).sum(1)[:, None] - 2 * b @ a.T + (a * a).sum(1)[None, :]
    return float(np.linalg.norm(ya[np.argmin(d2, axis=1)] - yb, axis=1).mean())


def calibration(grid: Grid, settings: WorldSettings, frames_per_point: int) -> dict[str, float]:
    rng = np.random.default_rng(settings.seed + 1000)
    caps = [capture(grid, replace(settings, session=s), frames_per_point, rng) for s in (0, 1)]
    out = {}
    for kind in ("raw", "comp"):
        for average in (True, False):
            out[f"{kind}_{'avg' if average else 'single'}"] = nn_error(
                fingerprints(caps[0], kind, average), fingerprints(caps[1], kind, average))
    return out


def real_data_statistics(grid: Grid, settings: WorldSettings, frames_per_point: int,
                         pair_frames: int = 250, n_pairs: int = 8) -> dict[str, float]:
    """Section 11's numbers on simulated raw amplitudes of one session. Room-wide numbers use every
    target; the nearest-frame distances use pairs of neighbouring targets (0.5 m apart) with
    `pair_frames` frames each, like the authors' sample (1000 frames, few positions)."""
    rng = np.random.default_rng(settings.seed + 2000)
    cap = capture(grid, settings, frames_per_point, rng)
    keep = ~cap["lost"]
    raw = cap["raw"][keep]
    per_frame = raw.reshape(len(raw), 3, -1).mean(2)  # per sensor
    targets = grid.targets()
    same_d, other_d, within = [], [], []
    for i in rng.choice(len(targets) - 1, size=n_pairs, replace=False):
        pair = replace(grid, heights=(targets[i].z,))
        a, b = targets[i], targets[i + 1]
        sub = replace(pair, origin=(a.x, a.y), size=(b.x - a.x, 0.0), points=(2, 1))
        if sub.size[0] <= 0:
            continue
        c = capture(sub, settings, pair_frames, rng)
        x, point = c["raw"][~c["lost"]], c["point"][~c["lost"]]
        pf = x.reshape(len(x), 3, -1).mean(2)
        within += [pf[point == p].std(0).mean() for p in (0, 1)]
        sq = (x * x).sum(1)
        d = np.sqrt(np.maximum(sq[:, None] - 2 * x @ x.T + sq[None, :], 0.0))
        np.fill_diagonal(d, np.inf)
        same = point[:, None] == point[None, :]
        same_d.append(np.median(np.where(same, d, np.inf).min(1)))
        other_d.append(np.median(np.where(same, np.inf, d).min(1)))
    return {"mean": raw.mean(), "max": raw.max(), "zeros_per_1e5": 1e5 * np.mean(raw == 0),
            "frame_mean_std_room": per_frame.std(0).mean(), "frame_mean_std_within": float(np.mean(within)),
            "nearest_same": float(np.median(same_d)), "nearest_other": float(np.median(other_d))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames-per-point", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-speed", action="store_true")
    args = ap.parse_args()
    settings = WorldSettings(seed=args.seed)
    grids = {name: load_grid(ROOT / "grids" / f"{name}.yaml") for name in ("quick", "5x5")}
    if not args.skip_speed:
        vec, single = throughput(grids["5x5"])
        print(f"throughput (per CPU second): vectorised {vec:,.0f} frames/s, per-frame {single:,.0f} frames/s")
    stats = real_data_statistics(grids["5x5"], settings, args.frames_per_point)
    print("raw amplitude statistics, 5x5 (real S3 sample: mean 13.4, max 36, ~26 zeros/1e5, frame-mean std "
          "0.9-1.0 room / 0.5 within, nearest same 12.4 / other 27.9):")
    print("  " + ", ".join(f"{k} {v:.2f}" for k, v in stats.items()))
    print(f"1-NN across sessions (train 0, test 1), mean 3-D error in m, {args.frames_per_point} frames/point; "
          "avg = per-point median fingerprint, single = every frame:")
    for name, grid in grids.items():
        r = calibration(grid, settings, args.frames_per_point)
        print(f"  {name:5s} ({len(grid.targets())} points): raw avg {r['raw_avg']:.3f}  comp avg {r['comp_avg']:.3f}"
              f"  | raw single {r['raw_single']:.3f}  comp single {r['comp_single']:.3f}")


if __name__ == "__main__":
    main()
