"""Randomised soak: short missions on a 2-point grid, each with 1-3 faults drawn from the fault list.

Seeded and bounded (missions, wall time). A mission that stops (abort, disk full) is resumed until every
point is captured; at the end no point may be lost and the true path may never have left the geofence.
Run with -s for the summary that docs/reliability.md quotes."""

import errno
import math
import random
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml

from collector.collect import CollectOptions, collect
from collector.grid import load_grid
from collector.mission import MissionAborted
from collector.recording import RecordingError, read_run
from collector.sim.drone import SimTello
from collector.sim.faults import FaultPlan

ROOT = Path(__file__).resolve().parents[1]
SEED, MISSIONS, WALL_BUDGET_S, MAX_SEGMENTS = 20240611, 16, 45.0, 4
FRAMES = 50


def _window(rng: random.Random, shortest: float, longest: float) -> tuple[float, float]:
    t0 = rng.uniform(4.5, 11.0)  # take-off ends at ~4 s; both points are captured by ~13 s
    return t0, t0 + rng.uniform(shortest, longest)


def _inject(kind: str, rng: random.Random, plan: FaultPlan, opts: dict, disk: dict) -> None:
    """Add one fault of `kind` to the plan / options."""
    if kind == "latency":
        plan.drone_windows.append((*_window(rng, 2, 8), "command_latency_s", rng.uniform(0.3, 0.8)))
    elif kind == "stale state":
        plan.drone_windows.append((*_window(rng, 0.5, 3), "stale_state", True))
    elif kind == "frozen video":
        plan.freeze_video.append(_window(rng, 1, 5))
    elif kind == "markers hidden":
        plan.hide_markers.append(_window(rng, 0.5, 3))
    elif kind == "tof spikes and dropouts":
        plan.tof_spikes.append((*_window(rng, 0.5, 2), rng.choice([-60, 60, 150])))
        plan.drone_windows.append((*_window(rng, 2, 8), "tof_dropout_rate", 0.5))
    elif kind == "battery falls fast":
        plan.drone_windows.append((*_window(rng, 6, 10), "battery_drain_factor", 60.0))
    elif kind == "sensor silent":
        plan.silent_sensors.setdefault(rng.choice([1, 2, 3]), []).append(_window(rng, 1, 6))
    elif kind == "30 % packet loss":
        opts["world"] = {"loss_probability": 0.3}
    elif kind == "bad datagrams":
        plan.corrupt_rate, plan.duplicate_rate, plan.reorder_rate = 0.1, 0.1, 0.1
    elif kind == "clock jump":
        plan.clock_jumps.append((rng.uniform(4.5, 11.0), rng.uniform(0.5, 2.0)))
    elif kind == "disk full":
        disk["fail_on"] = rng.choice([1, 2])
    else:
        raise ValueError(kind)


# What shows that a drawn fault actually happened (a window may open after the mission is over).
EVIDENCE = {
    "latency": "drone_command_latency_s_windows", "stale state": "drone_stale_state_windows",
    "frozen video": "video_frozen_frames", "markers hidden": "markers_hidden_frames",
    "tof spikes and dropouts": "tof_spike_samples", "battery falls fast": "drone_battery_drain_factor_windows",
    "sensor silent": "sensor_", "bad datagrams": "corrupted_datagrams", "clock jump": "clock_jumps",
}


def _happened(kind: str, plan: FaultPlan, stops: list[str]) -> bool:
    if kind == "30 % packet loss":
        return True
    if kind == "disk full":
        return "RecordingWriteError" in stops
    return any(k.startswith(EVIDENCE[kind]) and v for k, v in plan.injected.items())


KINDS = ["latency", "stale state", "frozen video", "markers hidden", "tof spikes and dropouts", "battery falls fast",
         "sensor silent", "30 % packet loss", "bad datagrams", "clock jump", "disk full"]


@pytest.fixture
def two_point_grid(tmp_path) -> Path:
    d = load_grid(ROOT / "grids" / "quick.yaml").to_dict()
    d["name"], d["area"]["points"], d["area"]["size"], d["heights"] = "soak", [2, 1], [0.5, 0.0], [1.2]
    d["capture"]["frames"] = FRAMES
    path = tmp_path / "soak.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def test_soak(tmp_path, two_point_grid, monkeypatch, capsys):
    import collector.recording.writer as recording

    grid = load_grid(two_point_grid)
    box, targets = grid.geofence, {t.point_id for t in grid.targets()}
    rc_outside, worst = [0], [-math.inf]
    real_send = SimTello.send_rc

    def send_rc(self, *rc):
        x, y, z, _ = self.true_pose_now()
        excess = max(box.min[0] - x, box.min[1] - y, box.min[2] - z if self.is_flying else -1,
                     x - box.max[0], y - box.max[1], z - box.max[2])
        worst[0] = max(worst[0], excess)
        rc_outside[0] += excess > 0
        return real_send(self, *rc)

    monkeypatch.setattr(SimTello, "send_rc", send_rc)
    disk = {"fail_on": None, "writes": 0}
    real_write = recording.pq.write_table

    def write_table(table, where, **kw):
        disk["writes"] += 1
        if disk["writes"] == disk["fail_on"]:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(table, where, **kw)

    monkeypatch.setattr(recording.pq, "write_table", write_table)

    rng = random.Random(SEED)
    t_start = time.perf_counter()
    drawn, injected, survived, lines = Counter(), Counter(), Counter(), []
    points_lost = missions = 0
    for m in range(MISSIONS):
        if time.perf_counter() - t_start > WALL_BUDGET_S:
            break
        missions += 1
        kinds = rng.sample(KINDS, rng.randint(1, 3))
        plan, opts = FaultPlan(seed=m), {}
        disk.update(fail_on=None, writes=0)
        for kind in kinds:
            _inject(kind, rng, plan, opts, disk)
        out = tmp_path / f"m{m}"
        run_dir, stops = None, []
        for _segment in range(MAX_SEGMENTS):
            try:
                if run_dir is None:
                    result = collect(CollectOptions(grid=two_point_grid, out=out, progress=False, rerun=False,
                                                    seed=m, faults=plan, **opts))
                else:
                    result = collect(CollectOptions(resume=run_dir, progress=False, rerun=False, faults=plan, **opts))
                run_dir = result.run_dir
                break
            except (MissionAborted, RecordingError) as e:  # landed and saved: resume, as a user would
                stops.append(type(e).__name__)
                run_dir = next(out.iterdir())
                disk["fail_on"] = None
        run = read_run(run_dir)
        lost = len(targets - set(run.meta["progress"]["done"]))
        points_lost += lost
        f = run.frames
        for pid in run.meta["progress"]["done"]:  # frames of at least one sensor, none twice
            sel = f.point_id == pid
            assert sel.sum() > 0
            assert np.unique(np.stack([f.sensor_id[sel], f.seq[sel]]), axis=1).shape[1] == sel.sum()
        happened = [k for k in kinds if _happened(k, plan, stops)]
        drawn.update(kinds)
        injected.update(happened)
        if lost == 0:
            survived.update(happened)
        lines.append(f"  mission {m}: {', '.join(happened) or 'none took effect'} "
                     f"(drawn: {', '.join(kinds)}) -> {run.meta['status']}, points lost {lost}, "
                     f"stops {stops or 'none'}, injected {dict(sorted(plan.injected.items()))}")
    wall = time.perf_counter() - t_start
    with capsys.disabled():
        print(f"\nSOAK seed {SEED}: {missions} missions, {sum(drawn.values())} faults drawn, "
              f"{sum(injected.values())} took effect, "
              f"{sum(survived.values())} survived, points lost {points_lost}, geofence violations {rc_outside[0]} "
              f"(closest approach {-worst[0]:.2f} m inside), {wall:.1f} s")
        print("\n".join(lines))
        print("  by fault (survived/took effect/drawn): "
              + ", ".join(f"{k} {survived[k]}/{injected[k]}/{v}" for k, v in sorted(drawn.items())))
    assert missions >= 4, f"only {missions} missions in {WALL_BUDGET_S} s"
    assert points_lost == 0
    assert rc_outside[0] == 0, f"left the geofence by {worst[0]:.3f} m"
    assert sum(injected.values()) >= missions and len(injected) >= 8  # most kinds really happened
