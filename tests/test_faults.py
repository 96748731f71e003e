"""One test per fault: the quick grid flown through `collect` with the fault injected; every point ends up
captured (after a resume where the fault stops the flight), every file reads back, the true path never
leaves the geofence, and the fault shows where it should (transitions, counters, meta.json).

Run with -s to see one outcome line per fault (docs/reliability.md quotes them)."""

import errno
import json
import math
import random
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from _missions import check_run, fly, states

from collector.collect import CollectOptions, collect
from collector.csi.parse import parse_line
from collector.grid_file import load_grid
from collector.mission.settings import MissionAborted
from collector.recording import RecordingWriteError, read_run
from collector.sensors.client import SensorClient
from collector.sensors.server import SensorServer
from collector.sim.drone import SimFaults, SimTello
from collector.sim.faults import FaultPlan, SensorFaults

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "grids" / "quick.yaml"
GRID = load_grid(QUICK)
N_TARGETS = len(GRID.targets())


def outcome(name: str, result=None, plan: FaultPlan | None = None, **extra) -> None:
    """One line per fault for the reliability notes."""
    parts = [f"FAULT {name}:"]
    if plan is not None:
        parts.append(f"injected {dict(sorted(plan.injected.items()))}")
    if result is not None:
        s = result.summary
        parts.append(f"points left {s['points_left']}, recoveries {s['recoveries']}, recaptures {s['recaptures']}, "
                     f"missing sensor-points {s['missing_sensor_points']}, stale {s['stale_states']}, "
                     f"frozen {s['frozen_frames']}, guard {s['guard_interventions']}, swaps {s['battery_swaps']}, "
                     f"label xy p95 {100 * s['label_error_xy_p95_m']:.1f} cm")
    parts += [f"{k} {v}" for k, v in extra.items()]
    print(" ".join(parts))


@pytest.fixture
def fence(monkeypatch):
    """Samples the true pose at every rc command; `fence.worst` > 0 means the geofence was crossed (m)."""
    box = GRID.geofence

    class Watch:
        worst = -math.inf

    real = SimTello.send_rc

    def send_rc(self, *rc):
        x, y, z, _ = self.true_pose_now()
        Watch.worst = max(Watch.worst, box.min[0] - x, box.min[1] - y, box.min[2] - z if self.is_flying else -1,
                          x - box.max[0], y - box.max[1], z - box.max[2])
        return real(self, *rc)

    monkeypatch.setattr(SimTello, "send_rc", send_rc)
    yield Watch
    assert Watch.worst <= 0.0, f"left the geofence by {Watch.worst:.3f} m"


# Clean quick-grid timeline (seed 0): take-off 0-4 s, captures at ~6.6-8.6, 11.4-13.4, 18.2-20.2 s, ...,
# flights between them (8.6-9.9 s: climbing from 1.0 to 1.4 m), landed at ~50 s.

def test_command_latency_spike(tmp_path, fence):
    plan = FaultPlan(drone_windows=[(8.0, 16.0, "command_latency_s", 0.6)])
    result = fly(tmp_path, faults=plan)
    outcome("command latency 0.6 s for 8 s", result, plan)
    assert plan.injected["drone_command_latency_s_windows"] == 1
    check_run(result.run_dir)


def test_lost_sensor_replies_are_resent(tmp_path, fence, monkeypatch):
    """30 % of the sensors' ACKs lost: START is re-sent until acknowledged, no capture is lost."""
    rng, dropped = random.Random(3), {"n": 0}
    real = SensorServer._reply

    def reply(self, msg, addr):
        if type(msg).__name__ == "Ack" and rng.random() < 0.3:
            dropped["n"] += 1
            return
        return real(self, msg, addr)

    monkeypatch.setattr(SensorServer, "_reply", reply)
    monkeypatch.setenv("CIUAV_SIM_SENSORS", "thread")  # the patched servers (and the count) in this process
    resends = _count_client_stats(monkeypatch)
    result = fly(tmp_path)
    outcome("30 % of sensor ACKs lost", result, acks_dropped=dropped["n"], start_resends=resends["start_resends"])
    assert dropped["n"] > 3 and resends["start_resends"] >= 1
    check_run(result.run_dir)


def test_stale_state_for_a_while(tmp_path, fence):
    plan = FaultPlan(drone_windows=[(9.0, 11.5, "stale_state", True)])
    result = fly(tmp_path, faults=plan)
    outcome("stale drone state 2.5 s", result, plan)
    assert result.stats.stale_states > 10
    check_run(result.run_dir)


def test_stale_state_too_long_lands_then_resume_finishes(tmp_path, fence, monkeypatch):
    landed = []
    real_land = SimTello.land
    monkeypatch.setattr(SimTello, "land", lambda self: (landed.append(self.clock.now()), real_land(self)))
    plan = FaultPlan(drone_windows=[(9.0, 30.0, "stale_state", True)])
    with pytest.raises(MissionAborted, match="stale"):
        fly(tmp_path, faults=plan)
    run_dir = next(tmp_path.iterdir())
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["status"] == "aborted" and "stale" in meta["status_info"]["error"]
    assert landed, "the drone was not landed after the abort"
    done = len(meta["progress"]["done"])
    result = collect(CollectOptions(resume=run_dir, progress=False, rerun=False))
    outcome("stale drone state 21 s", plan=plan, aborted_after=f"{done} points", resume_flew=result.stats.points_done)
    assert result.stats.points_done == N_TARGETS - done
    check_run(run_dir)


@pytest.mark.parametrize("window", [(8.7, 14.0), (20.3, 26.0)], ids=["climbing", "descending"])
def test_frozen_video(tmp_path, fence, window):
    """The camera repeats one picture for 5 s while the drone changes height: repeated pictures are ignored
    (the pose goes stale, marker-loss recovery), so the frozen fix never overrules the ToF height."""
    plan = FaultPlan(freeze_video=[window])
    result = fly(tmp_path, faults=plan)
    outcome(f"video frozen {window[0]}-{window[1]} s", result, plan)
    assert plan.injected["video_frozen_frames"] > 40
    assert result.stats.frozen_frames > 20 and result.stats.recoveries >= 1
    check_run(result.run_dir)


def test_markers_hidden_during_a_capture(tmp_path, fence):
    plan = FaultPlan(hide_markers=[(11.8, 13.5)])
    result = fly(tmp_path, faults=plan)
    outcome("markers hidden 1.7 s mid-capture", result, plan)
    assert plan.injected["markers_hidden_frames"] > 3
    assert result.stats.recoveries + result.stats.recaptures >= 1
    run = check_run(result.run_dir)
    assert run.frames.pose_valid.mean() > 0.9


def test_tof_spikes_and_dropouts(tmp_path, fence):
    plan = FaultPlan(tof_spikes=[(8.0, 9.5, 80), (12.0, 13.0, -50), (30.0, 31.0, 150)],
                     drone=SimFaults(tof_dropout_rate=0.4))
    result = fly(tmp_path, faults=plan)
    outcome("ToF spikes +80/-50/+150 cm and 40 % dropouts", result, plan)
    assert plan.injected["tof_spike_samples"] >= 10
    run = check_run(result.run_dir)
    ok = run.frames.pose_valid
    assert np.percentile(np.abs(run.frames.pose[ok, 2] - run.frames.truth[ok, 2]), 95) < 0.05


def test_battery_falls_fast_mid_flight(tmp_path, fence):
    plan = FaultPlan(drone_windows=[(10.0, 25.0, "battery_drain_factor", 60.0)])
    result = fly(tmp_path, faults=plan)
    outcome("battery drain x60 for 15 s", result, plan)
    assert result.stats.battery_swaps >= 1 and "battery swap" in states(result)
    check_run(result.run_dir)


def test_sensor_silent_for_part_of_the_mission(tmp_path, fence):
    plan = FaultPlan(silent_sensors={1: [(11.0, 22.0)]})
    result = fly(tmp_path, faults=plan)
    run = read_run(result.run_dir)
    missing = {int(p): v for p, v in run.meta["progress"]["missing_sensors"].items() if v}
    outcome("sensor 1 silent 11-22 s", result, plan, points_missing_sensor_1=sorted(missing))
    assert run.meta["status"] == "complete" and len(run.meta["progress"]["done"]) == N_TARGETS
    assert 1 <= len(missing) < N_TARGETS and all(v == [1] for v in missing.values())
    f = run.frames
    for pid in run.meta["progress"]["done"]:
        n1 = ((f.point_id == pid) & (f.sensor_id == 1)).sum()
        assert (n1 < 20) == (pid in missing), (pid, n1)  # missing exactly where (almost) nothing came
    assert sum(((f.point_id == p) & (f.sensor_id == 1)).sum() >= 95 for p in np.unique(f.point_id)) >= 4


def test_thirty_percent_packet_loss(tmp_path, fence):
    result = fly(tmp_path, world={"loss_probability": 0.3})
    run = read_run(result.run_dir)
    f, meta = run.frames, run.meta
    missing = {(int(p), s) for p, v in meta["progress"]["missing_sensors"].items() for s in v}
    outcome("30 % CSI packet loss", result, frames=len(f))
    assert meta["status"] == "complete" and len(meta["progress"]["done"]) == N_TARGETS
    for pid in meta["progress"]["done"]:
        for sid in (1, 2, 3):
            n = ((f.point_id == pid) & (f.sensor_id == sid)).sum()
            assert 50 <= n <= 95, (pid, sid, n)
            assert (n < 20) == ((pid, sid) in missing)  # short sensors are retried; missing only when empty
    lost = sum(result.stats.lost.values())
    assert 0.2 < lost / (lost + sum(result.stats.frames.values()) + 1) < 0.8  # lost counts every retry


def _count_client_stats(monkeypatch) -> dict:
    """Sum the SensorClient's per-capture statistics over a mission."""
    totals = {"bad": 0, "duplicates": 0, "reordered": 0, "lost": 0, "start_resends": 0}
    real = SensorClient.stop_capture

    def stop_capture(self):
        result = real(self)
        for st in result.stats.values():
            for k in totals:
                totals[k] += getattr(st, k)
        return result

    monkeypatch.setattr(SensorClient, "stop_capture", stop_capture)
    return totals


def test_corrupt_duplicate_reordered_datagrams(tmp_path, fence, monkeypatch):
    sent = {}  # (sensor, seq) -> the datagram before the fault touched it
    real_out = SensorFaults.outgoing

    def outgoing(self, payload, seq):
        sent[(self.sensor_id, seq)] = payload
        return real_out(self, payload, seq)

    monkeypatch.setattr(SensorFaults, "outgoing", outgoing)
    totals = _count_client_stats(monkeypatch)
    plan = FaultPlan(corrupt_rate=0.1, duplicate_rate=0.1, reorder_rate=0.1, seed=5)
    result = fly(tmp_path, faults=plan)
    outcome("10 % corrupted, 10 % duplicated, 10 % reordered CSI datagrams", result, plan,
            client={k: v for k, v in totals.items() if k != "start_resends"})
    assert plan.injected["corrupted_datagrams"] > 100
    assert totals["bad"] > 0.3 * plan.injected["corrupted_datagrams"]
    assert totals["duplicates"] > 0.5 * plan.injected["duplicated_datagrams"]
    assert totals["reordered"] > 0.5 * plan.injected["reordered_datagrams"]
    run = check_run(result.run_dir, min_share=0.7)
    f = run.frames
    for i in range(len(f)):  # every recorded frame is the one the sensor produced, bit for bit
        clean = parse_line(sent[(int(f.sensor_id[i]), int(f.seq[i]))])
        assert clean.timestamp == f.timestamp[i] and clean.rssi == f.rssi[i] and clean.agc_gain == f.agc_gain[i]
        np.testing.assert_array_equal(np.nan_to_num(np.asarray(clean.csi)), np.nan_to_num(f.csi[i]))


def test_clock_jumps(tmp_path, fence):
    """The host stalls: simulated time jumps 3 s while holding for a capture and 1.5 s in flight."""
    plan = FaultPlan(clock_jumps=[(7.0, 3.0), (14.0, 1.5)])
    result = fly(tmp_path, faults=plan)
    outcome("clock jumps 3 s (capture) and 1.5 s (flight)", result, plan)
    assert plan.injected["clock_jumps"] == 2
    check_run(result.run_dir)


def test_disk_full_on_the_third_capture_then_resume(tmp_path, fence, monkeypatch):
    import collector.recording.writer as recording

    calls = {"n": 0}
    real = recording.pq.write_table

    def write_table(table, where, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(table, where, **kw)

    monkeypatch.setattr(recording.pq, "write_table", write_table)
    with pytest.raises(RecordingWriteError, match="ENOSPC") as e:
        fly(tmp_path)
    run_dir = next(tmp_path.iterdir())
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["status"] == "aborted" and "ENOSPC" in meta["status_info"]["error"]
    assert len(meta["progress"]["done"]) == 2 and len(read_run(run_dir).frames) > 500  # earlier captures intact
    assert not list(run_dir.rglob("*.tmp"))
    monkeypatch.setattr(recording.pq, "write_table", real)
    result = collect(CollectOptions(resume=run_dir, progress=False, rerun=False))
    outcome("ENOSPC on the 3rd capture", error=str(e.value).split(": ", 1)[-1][:60],
            resume_flew=result.stats.points_done)
    assert result.stats.points_done == N_TARGETS - 2
    check_run(run_dir)


KILLER = textwrap.dedent("""
    import os, signal, sys
    import collector.recording.writer as rec
    real, n = rec.{target}, [0]
    def patched(*a, **kw):
        n[0] += 1
        if n[0] == 3:
            {kill}
        return real(*a, **kw)
    rec.{target} = patched
    from collector.cli import main
    sys.exit(main(sys.argv[1:]))
""")
KILLS = {
    # SIGKILL with the third capture's temporary file half written
    "mid-write": ("pq", "a[1].write(b'PAR1 half a file'); a[1].flush(); os.kill(os.getpid(), signal.SIGKILL)"),
    # SIGKILL after the third capture was renamed into place but before meta.json listed it
    "after-rename": ("os", "real(*a, **kw); os.kill(os.getpid(), signal.SIGKILL)"),
}


@pytest.mark.parametrize("when", KILLS)
def test_sigkill_while_a_capture_is_written_then_resume(tmp_path, when):
    target, kill = KILLS[when]
    if target == "pq":
        script = KILLER.format(target="pq.write_table", kill=kill)
    else:  # count renames of capture files only
        script = KILLER.format(target="os.replace", kill=kill).replace(
            "n[0] += 1", "n[0] += str(a[1]).endswith('.parquet')")
    out = tmp_path / "runs"
    proc = subprocess.run([sys.executable, "-c", script, "--grid", str(QUICK), "--out", str(out), "--quiet",
                           "--no-rerun"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr[-2000:]
    run_dir = next(out.iterdir())
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["status"] == "running" and len(meta["progress"]["done"]) == 2
    leftovers = sorted(p.name for p in run_dir.rglob("*") if p.is_file() and p.suffix in (".tmp", ".parquet"))
    result = collect(CollectOptions(resume=run_dir, progress=False, rerun=False))
    outcome(f"SIGKILL {when}", leftovers=leftovers, resume_flew=result.stats.points_done)
    assert result.stats.points_done == N_TARGETS - 2
    assert not list(run_dir.rglob("*.tmp"))
    check_run(run_dir)


def test_resume_of_a_finished_run_changes_nothing(tmp_path, fence, monkeypatch, capsys):
    """Nothing left to fly: the resume says the run is complete and does not take off (it used to take off and
    land again); the captures are verified in full first (a damaged one would be re-queued and flown)."""
    from collector import cli

    first = fly(tmp_path)
    before = {p.name: p.stat().st_mtime_ns for p in (first.run_dir / "captures").iterdir()}
    takeoffs = []
    monkeypatch.setattr(SimTello, "takeoff", lambda self: takeoffs.append(1))
    result = collect(CollectOptions(resume=first.run_dir, progress=False, rerun=False))
    meta = json.loads((first.run_dir / "meta.json").read_text())
    outcome("resume of a complete run", already_complete=result.summary["already_complete"], takeoffs=len(takeoffs))
    assert result.summary["already_complete"] and result.stats.points_done == 0 and takeoffs == []
    assert meta["status"] == "complete" and meta["progress"]["resumes"][-1]["problems"] == []
    assert {p.name: p.stat().st_mtime_ns for p in (first.run_dir / "captures").iterdir()} == before
    assert cli.main(["--resume", str(first.run_dir), "--quiet"]) == 0 and takeoffs == []
    assert "already complete" in capsys.readouterr().out
    check_run(first.run_dir)
