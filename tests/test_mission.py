"""The collection mission end to end on the simulated ("mocked") drone: real state machine, vision, PID,
UDP sensors, recording and Rerun, with faults injected."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _missions import check_run, fly, states

from collector.collect import CollectInterrupted, CollectOptions, collect
from collector.grid_file import load_grid
from collector.recording import read_run
from collector.sim.drone import SimFaults, SimTello
from collector.sim.faults import FaultPlan

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "grids" / "quick.yaml"
N_TARGETS = len(load_grid(QUICK).targets())


def test_full_small_mission(tmp_path):
    result = fly(tmp_path, rerun=True)
    run = check_run(result.run_dir)
    f = run.frames
    assert f.pose_valid.mean() > 0.95 and f.in_tolerance.mean() > 0.8
    ok = f.pose_valid
    err_xy = np.hypot(*(f.pose[ok, :2] - f.truth[ok, :2]).T)
    assert np.median(err_xy) < 0.03 and np.percentile(err_xy, 95) < 0.10
    assert np.median(np.abs(f.pose[ok, 2] - f.truth[ok, 2])) < 0.03
    # Labels are where the drone was, near the target.
    assert np.percentile(np.hypot(*(f.truth[:, :2] - f.target[:, :2]).T), 95) < 0.10
    seq = states(result)
    assert seq[0] == "takeoff" and seq[-1] == "done" and seq.count("capture") == N_TARGETS
    assert result.summary["points_left"] == 0
    # The Rerun file reads back and verifies.
    from rerun.chunk import RrdReader

    rrd = result.run_dir / "flight.rrd"
    assert RrdReader(rrd).recordings()
    subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)], check=True, capture_output=True)


def _wait_for(path: Path, cond, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            meta = json.loads(path.read_text())
            if cond(meta):
                return meta
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting on {path}")


def _start_cli(out: Path) -> tuple[subprocess.Popen, Path]:
    # A shell that starts jobs in the background (nohup, `cmd &` without job control) hands its children
    # SIGINT ignored, and Python then never raises KeyboardInterrupt: give the CLI Ctrl-C, as a terminal does
    # (in the child itself: a preexec_fn can deadlock a threaded parent).
    start = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
             "sys.argv[0] = 'collect'; runpy.run_module('collector.cli', run_name='__main__')")
    proc = subprocess.Popen([sys.executable, "-c", start, "--grid", str(QUICK), "--out", str(out),
                             "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list(out.glob("*/meta.json")):
        time.sleep(0.05)
    runs = list(out.glob("*"))
    assert runs, proc.communicate(timeout=5)
    return proc, runs[0]


@pytest.mark.parametrize("how", ["sigkill", "sigint"])
def test_stop_mid_mission_then_resume(tmp_path, how):
    proc, run_dir = _start_cli(tmp_path)
    _wait_for(run_dir / "meta.json", lambda m: len(m["progress"]["done"]) >= 3, 120)
    time.sleep(0.3)  # into the next flight or capture
    proc.send_signal(signal.SIGKILL if how == "sigkill" else signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    meta = json.loads((run_dir / "meta.json").read_text())
    done_before = set(meta["progress"]["done"])
    assert 3 <= len(done_before) < N_TARGETS, f"the mission ended before the signal ({len(done_before)} points)"
    if how == "sigint":
        assert proc.returncode == 130 and "--resume" in err
        assert meta["status"] == "interrupted"
        assert "Ctrl-C" in err or "interrupted" in err
    before = {p: (run_dir / "captures" / f"point_{p:05d}.parquet").stat().st_mtime_ns for p in done_before}
    result = collect(CollectOptions(resume=run_dir, progress=False, rerun=True))
    run = check_run(result.run_dir)
    # Finished points were not captured again; the rest were captured exactly once.
    for p, mtime in before.items():
        assert (run_dir / "captures" / f"point_{p:05d}.parquet").stat().st_mtime_ns == mtime
    assert result.stats.points_done == N_TARGETS - len(done_before)
    assert len(run.meta["progress"]["resumes"]) >= 1
    assert (run_dir / "flight.2.rrd").exists() or how == "sigint"


def test_low_battery_swaps_and_finishes(tmp_path):
    result = fly(tmp_path, faults=FaultPlan(drone=SimFaults(battery_drain_factor=25.0)))
    assert result.stats.battery_swaps >= 1
    assert "battery swap" in states(result)
    check_run(result.run_dir)


def test_markers_lost_for_a_while(tmp_path):
    plan = FaultPlan(hide_markers=[(14.0, 17.0)])
    result = fly(tmp_path, faults=plan)
    assert plan.injected["markers_hidden_frames"] > 20
    assert result.stats.recoveries >= 1 and "lost-marker recovery" in states(result)
    check_run(result.run_dir)


def test_silent_sensor_is_recorded_missing(tmp_path):
    plan = FaultPlan(silent_sensors={2: [(0.0, math.inf)]})
    result = fly(tmp_path, faults=plan)
    run = read_run(result.run_dir)
    assert run.meta["status"] == "complete"
    missing = run.meta["progress"]["missing_sensors"]
    assert len(missing) == N_TARGETS and all(v == [2] for v in missing.values())
    assert not (run.frames.sensor_id == 2).any()
    assert len(result.stats.missing) == N_TARGETS


def test_geofence_holds_under_bad_estimates(tmp_path, monkeypatch):
    """Vision glitches of half a metre near the fence: the true path never leaves the fence."""
    grid = load_grid(QUICK).to_dict()
    grid["area"]["origin"] = [0.75, 0.75]  # the grid's corner point sits at the fence margin
    path = tmp_path / "edge.yaml"
    import yaml

    path.write_text(yaml.safe_dump(grid))
    fence = load_grid(path).geofence
    worst = []
    real_send = SimTello.send_rc

    def send_rc(self, *rc):
        x, y, z, _ = self.true_pose_now()
        worst.append(max(fence.min[0] - x, fence.min[1] - y, fence.min[2] - z if self.is_flying else -1,
                         x - fence.max[0], y - fence.max[1], z - fence.max[2]))
        return real_send(self, *rc)

    monkeypatch.setattr(SimTello, "send_rc", send_rc)
    glitches = [(t, t + 0.4, -0.5 if i % 2 else 0.5, -0.5) for i, t in enumerate(np.arange(8.0, 40.0, 4.0))]
    plan = FaultPlan(vision_offset=glitches)
    result = fly(tmp_path / "runs", grid=path, faults=plan)
    assert plan.injected["vision_offset_frames"] > 10
    assert max(worst) <= 0.0, f"left the geofence by {max(worst):.3f} m"
    assert result.summary["guard_interventions"] > 0
    assert result.summary["points_left"] == 0


def test_keyboard_interrupt_lands_and_saves(tmp_path, monkeypatch):
    import collector.mission.machine as machine

    calls = {"n": 0}
    real = machine.Mission._capture

    def capture(self):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(self)

    monkeypatch.setattr(machine.Mission, "_capture", capture)
    with pytest.raises(CollectInterrupted) as e:
        fly(tmp_path)
    run = read_run(e.value.run_dir)
    assert run.meta["status"] == "interrupted" and len(run.meta["progress"]["done"]) == 2
    monkeypatch.setattr(machine.Mission, "_capture", real)
    result = collect(CollectOptions(resume=e.value.run_dir, progress=False, rerun=False))
    check_run(result.run_dir)


def test_bad_grid_is_a_clear_cli_error(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("schema: 1\nname: x\n")
    out = subprocess.run([sys.executable, "-m", "collector.cli", "--grid", str(bad), "--out", str(tmp_path)],
                         cwd=ROOT, capture_output=True, text=True, env={**os.environ})
    assert out.returncode == 2 and "bad.yaml" in out.stderr and "missing" in out.stderr
