"""A small dataset in the authors' published npy format, made from the simulated world (docs/small-data.md).

Shaped like the one small real set we tried: 1,000 training samples at 462 of the 550 positions of a
10 x 11 grid (0.5 m pitch) at five heights, 1-10 samples per position (median 2), one frame per sensor
per sample, 51 amplitudes per frame and no gains; 100 test samples from a separate capture (the drone
settles anew at each point, later in time), 82 of them at positions that also occur in training. Both
captures come from one session of one room, so the fingerprints are as stable across the two captures
as in the paper's room; what is hard is learning them from about two samples per position.

This is the one place in `localization` that asks the simulator for CSI (`_world_frames`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collector.grid import Grid
from collector.grid_file import load_grid

GRID = Path(__file__).resolve().parents[1] / "grids" / "5x5.yaml"  # the room (walls, sensors) only
N_VALUES = 51  # amplitudes per frame in the authors' format (LLTF -26..-1, +1..+25)


@dataclass(frozen=True)
class SmallSetSpec:
    n_train: int = 1000
    n_test: int = 100
    train_positions: int = 462
    test_seen: int = 82  # test samples at positions that also occur in training
    nx: int = 10
    ny: int = 11
    pitch_m: float = 0.5
    origin: tuple[float, float] = (1.25, 1.0)
    heights: tuple[float, ...] = (0.75, 1.05, 1.35, 1.65, 1.95)
    max_per_position: int = 10
    sample_spacing_s: float = 0.2  # samples of one position: frames 0.2 s apart within one capture
    hover_offset_m: float = 0.001  # where the drone settles at a point, per capture
    warmup_frames: int = 4
    # The real set's amplitudes lie in 0..36 (no interference bursts) and its fingerprints are stable across
    # captures (1-NN exact at every seen test position). The default world is not (docs/small-data.md: 1-NN
    # 2.2 m at seen positions): its 4 mm hover offset, per-packet AGC jitter, rotor fading and 27 dB estimation
    # SNR each move an uncompensated fingerprint more than 0.5 m of travel does. This world is quieter.
    world: tuple[tuple[str, object], ...] = (
        ("burst_start_probability", 0.0), ("first_word_invalid_probability", 0.0), ("estimation_snr_db", 35.0),
        ("fading_std", 0.01), ("agc", (("measure_jitter_db", 0.0), ("split_jitter_db", 0.0))))
    session: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        n_pos = self.nx * self.ny * len(self.heights)
        if not 0 < self.train_positions <= n_pos or not 0 <= self.test_seen <= self.n_test:
            raise ValueError(f"SmallSetSpec: train_positions must be in 1..{n_pos}, test_seen in 0..n_test")
        if not self.train_positions <= self.n_train <= self.train_positions * self.max_per_position:
            raise ValueError(f"SmallSetSpec: n_train {self.n_train} cannot spread over {self.train_positions} "
                             f"positions with 1..{self.max_per_position} samples each")
        if self.n_test - self.test_seen > n_pos - self.train_positions:
            raise ValueError("SmallSetSpec: not enough unseen positions for the unseen test samples")


def positions(spec: SmallSetSpec) -> np.ndarray:
    """Every grid position (P, 3), metres in the room frame."""
    x = spec.origin[0] + spec.pitch_m * np.arange(spec.nx)
    y = spec.origin[1] + spec.pitch_m * np.arange(spec.ny)
    g = np.stack(np.meshgrid(x, y, spec.heights, indexing="ij"), axis=-1)
    return g.reshape(-1, 3)


def samples_per_position(n_positions: int, total: int, most: int, rng: np.random.Generator) -> np.ndarray:
    """1..most samples per position summing to `total`: geometric counts (median 2 at the default sizes)."""
    counts = np.clip(rng.geometric(n_positions / total, n_positions), 1, most)
    while counts.sum() != total:  # nudge random positions up or down until the total is exact
        i = int(rng.integers(n_positions))
        if counts.sum() < total and counts[i] < most:
            counts[i] += 1
        elif counts.sum() > total and counts[i] > 1:
            counts[i] -= 1
    return counts


def _world_frames(grid: Grid, spec: SmallSetSpec, where: np.ndarray, times: np.ndarray,
                  rng: np.random.Generator) -> np.ndarray:
    """Amplitudes (N, 3, 51) the three sensors see from drone positions `where` (N, 3) at `times` (N,)."""
    from collector.rig import simulated_world

    settings = dict(spec.world)
    world = simulated_world(grid, seed=spec.seed, session=spec.session, agc=dict(settings.pop("agc", ())),
                            **settings)
    out = np.zeros((len(where), len(world.sensor_ids), N_VALUES))
    # Each kept frame is the last of a short burst at its spot, the AGC loop started afresh there: in a real
    # capture hundreds of frames precede it and the loop has settled on the point (a loop carried over from
    # the previous point flips 1 dB gain steps, which the real set does not show).
    offsets = np.arange(-spec.warmup_frames, 1) / 50.0
    for s, sid in enumerate(world.sensor_ids):
        for i, (p, t) in enumerate(zip(where, times, strict=True)):
            frames = world.frames(sid, np.repeat(p[None], len(offsets), axis=0), t + offsets, rng)
            out[i, s] = np.abs(frames["csi"][-1, :N_VALUES])
    return out


def _capture(grid: Grid, spec: SmallSetSpec, xyz: np.ndarray, counts: np.ndarray, t0: float,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One capture visiting positions `xyz` in order, `counts` samples at each: (data, labels) as the authors."""
    where, times, labels, t = [], [], [], t0
    for p, n in zip(xyz, counts, strict=True):
        settle = p + rng.normal(0.0, spec.hover_offset_m, 3)
        where.append(np.repeat(settle[None], n, axis=0))
        times.append(t + spec.sample_spacing_s * np.arange(n))
        labels.append(np.repeat(p[None], n, axis=0))
        t += spec.sample_spacing_s * n + 5.0  # flying to the next point
    where, times, labels = np.concatenate(where), np.concatenate(times), np.concatenate(labels)
    data = _world_frames(grid, spec, where, times, rng)
    return data, np.repeat(labels[:, None, :], data.shape[1], axis=1)


def simulate_small_set(spec: SmallSetSpec = SmallSetSpec(), grid: Grid | None = None  # noqa: B008
                       ) -> dict[str, np.ndarray]:
    """{"train_data", "train_label", "test_data", "test_label"} in the authors' shapes (N, 3, 51) / (N, 3, 3)."""
    grid = grid or load_grid(GRID)
    rng = np.random.default_rng([spec.seed, spec.session, 11])
    pos = positions(spec)
    order = rng.permutation(len(pos))
    seen, unseen = np.sort(order[:spec.train_positions]), order[spec.train_positions:]
    counts = samples_per_position(len(seen), spec.n_train, spec.max_per_position, rng)
    train_data, train_label = _capture(grid, spec, pos[seen], counts, 0.0, rng)
    test_pos = np.sort(np.r_[rng.choice(seen, spec.test_seen, replace=False),
                             rng.choice(unseen, spec.n_test - spec.test_seen, replace=False)])
    test_data, test_label = _capture(grid, spec, pos[test_pos], np.ones(len(test_pos), int), 20_000.0, rng)
    return {"train_data": train_data, "train_label": train_label, "test_data": test_data, "test_label": test_label}


def write_small_set(out: Path, spec: SmallSetSpec = SmallSetSpec()) -> dict[str, Path]:  # noqa: B008
    """The four .npy files into folder `out`; returns their paths by name."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, array in simulate_small_set(spec).items():
        paths[name] = out / f"{name}.npy"
        np.save(paths[name], array)
    return paths


def import_small_set(out: Path, spec: SmallSetSpec = SmallSetSpec()) -> tuple[Path, Path]:  # noqa: B008
    """Write the set and import it with `localize import npy`'s importer: (train run, test run)."""
    from localization.importers import import_npy

    paths = write_small_set(out / "npy", spec)
    train = import_npy(paths["train_data"], paths["train_label"], out / "train", session=0)
    test = import_npy(paths["test_data"], paths["test_label"], out / "test", session=1)
    return train, test
