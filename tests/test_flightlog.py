"""The flight log as the replay reads it: a quick-grid flight's .rrd holds marker outlines on the camera,
the camera footprint, the drone before take-off, separate plots, CSI heat maps, the state timeline; a
resumed segment continues the timeline; `make replay` finds the newest run that has a flight log."""

import collections
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _missions import fly
from rerun.chunk import RrdReader

from collector.flightlog import TIMELINE, FlightLog, newest_run, next_rrd_path, replay_command, segments
from collector.flightlog import replay as replay_cli
from collector.flightlog.scene import DONE_COLOR, PLOTS, footprint
from collector.grid_file import load_grid

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "grids" / "quick.yaml"


def read_rrd(path: Path) -> dict[str, list]:
    """entity path -> record batches of its temporal and static chunks."""
    out = collections.defaultdict(list)
    for chunk in RrdReader(path).stream():
        out[chunk.entity_path].append(chunk.to_record_batch())
    return out


def column(batches, name: str) -> list:
    return [v for b in batches if name in b.schema.names for v in b.column(name).to_pylist()]


def times_s(batches) -> np.ndarray:
    ns = [b.column(TIMELINE).cast("int64").to_numpy() for b in batches if TIMELINE in b.schema.names]
    return np.concatenate(ns) / 1e9 if ns else np.zeros(0)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    result = fly(tmp_path_factory.mktemp("flightlog"), rerun=True, seed=3)
    return result, read_rrd(result.run_dir / "flight.rrd")


def test_camera_shows_detected_marker_outlines_and_ids(flight):
    _, rrd = flight
    strips = column(rrd["/camera/markers"], "LineStrips2D:strips")
    labels = column(rrd["/camera/markers"], "LineStrips2D:labels")
    known = {m.id for m in load_grid(QUICK).aruco.markers}
    assert len(column(rrd["/camera/image"], "EncodedImage:blob")) >= 5
    seen = [row for row in strips if row]
    assert len(seen) >= 5, "most camera frames in flight see markers"
    assert all(len(s) == 5 for row in seen for s in row)  # closed quads
    assert {int(x) for row in labels if row for x in row} <= known


def test_footprint_lies_on_the_floor_under_the_drone(flight):
    _, rrd = flight
    quads = [np.array(row[0]) for row in column(rrd["/room/camera_footprint/floor"], "LineStrips3D:strips") if row]
    assert quads and all(np.allclose(q[:, 2], 0, atol=1e-4) for q in quads)
    centre = np.mean([q[:4].mean(axis=0) for q in quads], axis=0)
    assert 2.5 < centre[0] < 4.0 and 2.5 < centre[1] < 4.0  # the quick grid is at x, y in 3.0..3.5


def test_footprint_geometry_level_camera_at_1m():
    from collector.drone.base import TELLO

    k, (w, h) = TELLO.camera, TELLO.image_size
    quad, c = footprint((3.0, 3.0, 1.0), 0.0, 0.0, 0.0, k, (0.0, 0.0, 0.0), TELLO.image_size)
    # Level at 1 m: the camera sees w/fx by h/fy metres of floor around the point below it.
    assert sorted(np.ptp(quad[:, :2], axis=0)) == pytest.approx(sorted([w / k.fx, h / k.fy]), rel=1e-6)
    assert quad[:, :2].mean(axis=0) == pytest.approx([3.0, 3.0], abs=0.01)
    assert c == pytest.approx([3.0, 3.0, 1.0])
    # Yawed 90 degrees the quad turns with it; tilted past the horizon a ray misses the floor.
    quad90, _ = footprint((3.0, 3.0, 1.0), 90.0, 0.0, 0.0, k, (0.0, 0.0, 0.0), TELLO.image_size)
    assert sorted(np.ptp(quad90[:, :2], axis=0)) == pytest.approx(sorted(np.ptp(quad[:, :2], axis=0)), rel=1e-6)
    assert np.ptp(quad90[:, 0]) == pytest.approx(np.ptp(quad[:, 1]), rel=1e-6)
    assert footprint((3.0, 3.0, 1.0), 0.0, 80.0, 0.0, k, (0, 0, 0), TELLO.image_size) is None


def test_drone_is_there_before_take_off_and_targets_end_green(flight):
    result, rrd = flight
    t_true = times_s(rrd["/room/drone/true"])
    takeoff = next(t for t, _, new, _ in result.stats.transitions if new == "takeoff")
    assert t_true.min() <= takeoff  # the drone is drawn on its pad from the start
    colors = column(rrd["/room/targets"], "Points3D:colors")
    last = colors[-1]
    packed_done = (DONE_COLOR[0] << 24) | (DONE_COLOR[1] << 16) | (DONE_COLOR[2] << 8) | 255
    assert len(last) == len(load_grid(QUICK).targets()) and all(c == packed_done for c in last)


def test_plots_are_separate_with_named_lines(flight):
    _, rrd = flight
    for path, (_, lines) in PLOTS.items():
        batches = rrd["/" + path]
        names = [n for row in column(batches, "SeriesLines:names") if row for n in row]
        assert names == [n for n, _ in lines], path
        rows = [r for r in column(batches, "Scalars:scalars") if r is not None]
        assert len(rows) > 50 and all(len(r) == len(lines) for r in rows), path
    battery = np.array([r[0] for r in column(rrd["/plots/battery"], "Scalars:scalars")])
    assert 50 < np.nanmax(battery) <= 100
    x = np.array(column(rrd["/plots/x"], "Scalars:scalars"), dtype=float)
    ok = np.isfinite(x).all(axis=1)
    assert np.median(np.abs(x[ok, 0] - x[ok, 1])) < 0.03  # estimate vs truth


def test_csi_heat_map_per_sensor_and_state_timeline(flight):
    result, rrd = flight
    n = len(load_grid(QUICK).targets())
    for sid in (1, 2, 3):
        data = column(rrd[f"/csi/sensor_{sid}"], "Tensor:data")
        assert len(data) == n
        shape = [d["size"] for d in data[0]["shape"]] if isinstance(data[0], dict) else None
        assert shape is None or (80 <= shape[0] <= 100 and shape[1] >= 50)
    states = [s for row in column(rrd["/mission/state"], "StateChange:state") for s in row]
    assert states == [new for _, _, new, _ in result.stats.transitions]
    texts = [t for row in column(rrd["/log/events"], "TextLog:text") for t in row]
    assert sum(t.startswith("captured point") for t in texts) == n


def test_rrd_verifies_and_summary_names_every_segment(flight):
    from collector.collect import format_summary

    result, _ = flight
    subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(result.run_dir / "flight.rrd")],
                   check=True, capture_output=True)
    assert f"replay: rerun {result.run_dir / 'flight.rrd'}" in format_summary(result)


def _segment(run_dir: Path, t0: float, t1: float, rec_id: str | None = None) -> FlightLog:
    fl = FlightLog(run_dir, recording_id=rec_id)
    for t in np.arange(t0, t1, 0.1):
        fl.log_step(float(t), estimate=(1.0, 2.0, 1.0, 0.0), truth=(1.0, 2.0, 1.0, 0.0), setpoint=None, image=None,
                    attitude=(0.0, 0.0), series={"battery": [90.0]})
    fl.close()
    return fl


def test_resumed_segment_continues_the_timeline(tmp_path):
    first = _segment(tmp_path, 0.0, 30.0)
    second = _segment(tmp_path, 0.0, 12.0, first.recording_id)  # the simulated clock restarts at 0
    assert [p.name for p in segments(tmp_path)] == ["flight.rrd", "flight.2.rrd"]
    t1 = times_s(read_rrd(first.path)["/plots/x"])
    t2 = times_s(read_rrd(second.path)["/plots/x"])
    assert t2.min() > t1.max()  # one timeline across the resume, no interleaved take-offs
    assert t2.max() - t2.min() == pytest.approx(t1.max() - t1.min() - 18.0, abs=0.5)
    assert {r.recording_id for p in (first.path, second.path) for r in RrdReader(p).recordings()} == \
        {first.recording_id}
    assert replay_command(tmp_path) == f"rerun {first.path} {second.path}"


def test_segments_sort_numerically_and_next_path(tmp_path):
    for name in ("flight.rrd", "flight.10.rrd", "flight.2.rrd", "flight.x.rrd", "flightplan.rrd"):
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in segments(tmp_path)] == ["flight.rrd", "flight.2.rrd", "flight.10.rrd"]
    assert next_rrd_path(tmp_path).name == "flight.11.rrd"


def test_make_replay_picks_the_newest_run_with_a_flight_log(tmp_path, capsys):
    rec = tmp_path / "recordings"
    for name in ("2026-01-01_000000_quick_s0", "2026-06-01_000000_quick_s0", "sim_s3", "demo_s3"):
        (rec / name).mkdir(parents=True)
    old, new = rec / "2026-06-01_000000_quick_s0", rec / "2026-01-01_000000_quick_s0"
    (old / "flight.rrd").write_bytes(b"")
    (new / "flight.rrd").write_bytes(b"")
    (new / "flight.2.rrd").write_bytes(b"")
    now = time.time()
    os.utime(old / "flight.rrd", (now - 100, now - 100))  # the later name was flown first
    assert newest_run(rec) == new  # not the last in sort order (sim_s3/, which has no flight log)
    assert replay_cli.main([str(rec), "--print"]) == 0
    out = capsys.readouterr().out
    assert f"rerun {new / 'flight.rrd'} {new / 'flight.2.rrd'}" in out and "2 segments" in out
    empty = tmp_path / "empty"
    (empty / "sim_s0").mkdir(parents=True)
    assert replay_cli.main([str(empty)]) == 1
    assert "no flight log" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_replay_says_so_when_there_is_none(tmp_path):
    r = subprocess.run(["make", "-s", "-o", ".venv/.installed", "replay", "RECORDINGS=" + str(tmp_path),
                        "PY=" + sys.executable],
                       cwd=ROOT, capture_output=True, text=True, timeout=60,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode != 0 and "no flight log" in r.stderr and "//flight.rrd" not in r.stderr + r.stdout


def test_ten_minutes_at_100x_real_time_batched_without_drops(tmp_path):
    """Ten simulated minutes of 10 Hz steps at 100x real time (the mission runs at 20-40x): every
    sample is written, in a few send_columns batches rather than a chunk per sample."""
    fl = FlightLog(tmp_path)
    wall0 = time.monotonic()
    for t in np.arange(0, 600, 0.1):
        fl.log_step(float(t), estimate=(1.0, 2.0, 1.0, 0.0), truth=(1.0, 2.0, 1.0, 0.0),
                    setpoint=(1.0, 2.0, 1.0, 0.0), image=None, attitude=(0.0, 0.0),
                    series={"rc": [0, 0, 0, 0], "battery": [90.0], "height": [math.nan, 1.0]})
        if round(t * 10) % 10 == 0:
            time.sleep(0.01)
    wall = time.monotonic() - wall0
    fl.close()
    assert fl.dropped == 0 and fl.error is None
    rrd = read_rrd(fl.path)
    steps_per_sample = math.ceil(fl.SAMPLE_PERIOD_S / 0.1 - 1e-9)
    assert len(times_s(rrd["/plots/rc"])) == pytest.approx(6000 / steps_per_sample, abs=2)
    assert len(rrd["/plots/rc"]) <= 600 / fl.BATCH_S + wall / fl.BATCH_WALL_S + 2
