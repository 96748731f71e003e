"""Randomised soak: short missions on a 2-point grid, each with 1-3 faults drawn from the fault list.

Seeded and bounded (missions, wall time). A mission that stops (abort, disk full, Ctrl-C) is resumed until
every point is captured; at the end no point may be lost, the true path may never have left the geofence, and
`emergency()` may only have been called for a landing that failed by itself. Signals are real (`os.kill` of
this process, at a seeded rc command in flight and seeded polls of the landing). Run with -s for the summary
that docs/reliability.md quotes.

Hook for more faults: `EXTRA_KINDS` maps a fault name to `(inject, happened)`; `inject(rng, plan, opts, ctx)`
may set `opts` (e.g. `rerun=True` plus a full-disk patch of the flight log's sink, issue 14 item 10) and
`happened(plan, stops, ctx)` says whether it took effect."""

import errno
import math
import os
import random
import signal
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from _missions import write_two_point_grid
from _spoofing import Sent, spoof_after_each_frame

from collector.collect import CollectInterrupted, CollectOptions, collect
from collector.grid_file import load_grid
from collector.mission.landing import SafeLanding
from collector.mission.settings import MissionAborted
from collector.recording import RecordingError, capture_path, read_run
from collector.sim.drone import SimTello
from collector.sim.faults import FaultPlan

SEED, MISSIONS, WALL_BUDGET_S, MAX_SEGMENTS = 20240611, 16, 75.0, 5
EXTRA_KINDS: dict = {}  # name -> (inject(rng, plan, opts, ctx), happened(plan, stops, ctx) -> bool)
FRAMES = 50


def _window(rng: random.Random, shortest: float, longest: float) -> tuple[float, float]:
    t0 = rng.uniform(4.5, 11.0)  # take-off ends at ~4 s; both points are captured by ~13 s
    return t0, t0 + rng.uniform(shortest, longest)


def _inject(kind: str, rng: random.Random, plan: FaultPlan, opts: dict, disk: dict, ctx: dict) -> None:
    """Add one fault of `kind` to the plan / options (`ctx`: signals, spoofing, corruption for this mission)."""
    if kind in EXTRA_KINDS:
        EXTRA_KINDS[kind][0](rng, plan, opts, ctx)
    elif kind in ("double Ctrl-C in landing", "triple Ctrl-C in landing"):
        n = 1 if kind.startswith("double") else 2
        sig = lambda: rng.choice([signal.SIGINT, signal.SIGTERM])  # noqa: E731
        ctx["flight_signal"] = (rng.uniform(4.5, 11.0), sig())
        ctx["landing_signals"] = {k: sig() for k in sorted(rng.sample(range(1, 40), n))}
        ctx["signals_planned"] = 1 + n
    elif kind == "overflowing header values":
        ctx["spoof_line"] = rng.choice([("rssi", 40000), ("channel", 70000), ("cwb", 300), ("agc_gain", 70000),
                                        ("rssi", 10**20)])
    elif kind == "forged DONE":
        ctx["spoof_done_after"] = rng.randint(5, 15)
    elif kind == "corrupted capture before resume":
        ctx["corrupt"] = rng.random()
    elif kind == "latency":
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
    elif kind == "disk full with Rerun on":
        opts["rerun"] = True  # flight.rrd is /dev/full in test_soak: the log's writer gets ENOSPC
    else:
        raise ValueError(kind)


# What shows that a drawn fault actually happened (a window may open after the mission is over).
EVIDENCE = {
    "latency": "drone_command_latency_s_windows", "stale state": "drone_stale_state_windows",
    "frozen video": "video_frozen_frames", "markers hidden": "markers_hidden_frames",
    "tof spikes and dropouts": "tof_spike_samples", "battery falls fast": "drone_battery_drain_factor_windows",
    "sensor silent": "sensor_", "bad datagrams": "corrupted_datagrams", "clock jump": "clock_jumps",
}


def _happened(kind: str, plan: FaultPlan, stops: list[str], ctx: dict) -> bool:
    if kind in EXTRA_KINDS:
        return EXTRA_KINDS[kind][1](plan, stops, ctx)
    if kind.endswith("Ctrl-C in landing"):
        return len(ctx["signals_sent"]) == ctx["signals_planned"]
    if kind == "overflowing header values":
        return ctx["spoofed_lines"] > 0
    if kind == "forged DONE":
        return ctx["spoofed_dones"] > 0
    if kind == "corrupted capture before resume":
        return ctx["corrupted_found"]
    if kind == "30 % packet loss":
        return True
    if kind == "disk full":
        return "RecordingWriteError" in stops
    if kind == "disk full with Rerun on":
        return any("No space left" in str(s.get("stopped")) for s in ctx["flight_log"].values())
    return any(k.startswith(EVIDENCE[kind]) and v for k, v in plan.injected.items())


KINDS = ["latency", "stale state", "frozen video", "markers hidden", "tof spikes and dropouts", "battery falls fast",
         "sensor silent", "30 % packet loss", "bad datagrams", "clock jump", "disk full", "double Ctrl-C in landing",
         "triple Ctrl-C in landing", "overflowing header values", "forged DONE", "corrupted capture before resume",
         "disk full with Rerun on", *EXTRA_KINDS]


def _corrupt_one(run_dir: Path, u: float) -> Path | None:
    """Flip bytes inside one done capture's data pages (the footer stays intact)."""
    done = sorted(int(pid) for pid in (read_run(run_dir).meta["progress"]["done"]))
    if not done:
        return None
    path = capture_path(run_dir, done[int(u * len(done))])
    data = bytearray(path.read_bytes())
    mid = len(data) // 3
    data[mid:mid + 1500] = bytes(b ^ 0x5A for b in data[mid:mid + 1500])
    path.write_bytes(bytes(data))
    return path


def _patch_signals_and_spoofing(monkeypatch, ctx: dict) -> None:
    """The mission's `ctx` drives: signals (at an rc command after `flight_signal` time, at landing polls),
    datagrams forged from each simulated sensor's own socket, and records every emergency stop's reason."""
    real_wait = SimTello._wait_for
    real_emergency = SafeLanding.emergency

    def wait_for(drone, done, failed, timeout_s, what):
        if what != "land" or not ctx.get("landing_signals"):
            return real_wait(drone, done, failed, timeout_s, what)
        polls = [0]

        def polled():
            polls[0] += 1
            signum = ctx["landing_signals"].pop(polls[0], None)
            if signum is not None:
                ctx["signals_sent"].append(signum)
                os.kill(os.getpid(), signum)
            return done()

        return real_wait(drone, polled, failed, timeout_s, what)

    def forge(f: Sent) -> None:
        if ctx.get("spoof_line") and f.n == 7:
            f.forge_line(**dict([ctx["spoof_line"]]))
            ctx["spoofed_lines"] += 1
        if ctx.get("spoof_done_after") and f.n == ctx["spoof_done_after"]:
            f.forge_done(f.n)
            ctx["spoofed_dones"] += 1

    def emergency(landing, why):
        ctx["emergencies"].append(why)
        return real_emergency(landing, why)

    monkeypatch.setattr(SimTello, "_wait_for", wait_for)
    spoof_after_each_frame(monkeypatch, forge)
    monkeypatch.setattr(SafeLanding, "emergency", emergency)


@pytest.fixture
def two_point_grid(tmp_path) -> Path:
    return write_two_point_grid(tmp_path / "soak.yaml", "soak", FRAMES)


def test_soak(tmp_path, two_point_grid, monkeypatch, capsys):
    import collector.flightlog.log as fl_log
    import collector.recording.writer as recording

    monkeypatch.setenv("CIUAV_SIM_SENSORS", "thread")  # the spoofing faults patch the servers in this process

    grid = load_grid(two_point_grid)
    box, targets = grid.geofence, {t.point_id for t in grid.targets()}
    rc_outside, worst = [0], [-math.inf]
    real_send = SimTello.send_rc

    def send_rc(self, *rc):
        flight = ctx.get("flight_signal")
        if flight is not None and self.clock.now() >= flight[0]:
            ctx["flight_signal"] = None  # (the first signal raises out of here)
            ctx["signals_sent"].append(flight[1])
            os.kill(os.getpid(), flight[1])
        x, y, z, _ = self.true_pose_now()
        excess = max(box.min[0] - x, box.min[1] - y, box.min[2] - z if self.is_flying else -1,
                     x - box.max[0], y - box.max[1], z - box.max[2])
        worst[0] = max(worst[0], excess)
        rc_outside[0] += excess > 0
        return real_send(self, *rc)

    ctx: dict = {}
    monkeypatch.setattr(SimTello, "send_rc", send_rc)
    _patch_signals_and_spoofing(monkeypatch, ctx)
    emergencies_total, emergencies_not_landing = 0, 0
    disk = {"fail_on": None, "writes": 0}
    real_write = recording.pq.write_table

    def write_table(table, where, **kw):
        disk["writes"] += 1
        if disk["writes"] == disk["fail_on"]:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(table, where, **kw)

    monkeypatch.setattr(recording.pq, "write_table", write_table)
    monkeypatch.setattr(fl_log, "next_rrd_path", lambda run_dir: Path("/dev/full"))  # when a fault turns Rerun on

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
        ctx.clear()
        ctx.update(signals_sent=[], spoofed_lines=0, spoofed_dones=0, corrupted_found=False, emergencies=[])
        disk.update(fail_on=None, writes=0)
        for kind in kinds:
            _inject(kind, rng, plan, opts, disk, ctx)
        out = tmp_path / f"m{m}"
        run_dir, stops, corrupted = None, [], None
        for _segment in range(MAX_SEGMENTS):
            try:
                if run_dir is None:
                    result = collect(CollectOptions(grid=two_point_grid, out=out, progress=False, seed=m, faults=plan,
                                                    **({"rerun": False} | opts)))
                else:
                    result = collect(CollectOptions(resume=run_dir, progress=False, faults=plan,
                                                    **({"rerun": False} | opts)))
                run_dir = result.run_dir
                if "corrupt" in ctx and corrupted is None:  # damage a kept capture, then resume as a user would
                    corrupted = _corrupt_one(run_dir, ctx["corrupt"]) or False
                    continue
                break
            except (MissionAborted, RecordingError, CollectInterrupted) as e:  # landed and saved: resume
                stops.append(type(e).__name__)
                run_dir = next(out.iterdir())
                disk["fail_on"] = None
            finally:
                ctx["flight_signal"], ctx["landing_signals"] = None, {}  # signals belong to the first segment
        if corrupted:
            resumes = read_run(run_dir).meta["progress"]["resumes"]
            ctx["corrupted_found"] = any(str(corrupted) in pb for r in resumes for pb in r["problems"])
        emergencies_total += len(ctx["emergencies"])
        emergencies_not_landing += sum(not why.startswith("landing failed") for why in ctx["emergencies"])
        run = read_run(run_dir, strict=True)
        ctx["flight_log"] = run.meta.get("flight_log", {})
        lost = len(targets - set(run.meta["progress"]["done"]))
        points_lost += lost
        f = run.frames
        for pid in run.meta["progress"]["done"]:  # frames of at least one sensor, none twice
            sel = f.point_id == pid
            assert sel.sum() > 0
            assert np.unique(np.stack([f.sensor_id[sel], f.seq[sel]]), axis=1).shape[1] == sel.sum()
        happened = [k for k in kinds if _happened(k, plan, stops, ctx)]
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
              f"(closest approach {-worst[0]:.2f} m inside), emergency stops {emergencies_total} "
              f"({emergencies_not_landing} not caused by a failed landing), {wall:.1f} s")
        print("\n".join(lines))
        print("  by fault (survived/took effect/drawn): "
              + ", ".join(f"{k} {survived[k]}/{injected[k]}/{v}" for k, v in sorted(drawn.items())))
    assert missions >= 4, f"only {missions} missions in {WALL_BUDGET_S} s"
    assert points_lost == 0
    assert rc_outside[0] == 0, f"left the geofence by {worst[0]:.3f} m"
    assert emergencies_not_landing == 0
    assert sum(injected.values()) >= missions and len(injected) >= 8  # most kinds really happened
