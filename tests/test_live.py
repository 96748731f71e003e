"""Live localization: causal clean-up equals training's (causal) batch clean-up, and end to end over UDP with the
simulated world: positions follow the drone, one line per anchor frame, a silent sensor degrades and recovers."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch

from collector.clock import SimClock
from collector.grid_file import load_grid
from collector.sim.direct import world_samples
from collector.sim.faults import FaultPlan
from collector.sim.world import CsiWorld, WorldSettings
from localization.checkpoint import save_checkpoint
from localization.live import LiveLocalizer, _Stream, run_live
from localization.signal import Preprocess, preprocess_stream
from localization.train import TrainConfig, train_model

GRID = load_grid("grids/quick.yaml")
SQUARE = np.array([[3.0, 3.0, 1.2], [3.6, 3.0, 1.2], [3.6, 3.6, 1.2], [3.0, 3.6, 1.2]])
SPEED = 0.3


def along(square: np.ndarray, step: float, shift: float = 0.0) -> np.ndarray:
    closed = np.vstack([square, square[:1]])
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))]
    s = np.arange(shift, cum[-1], step)
    return np.stack([np.interp(s, cum, closed[:, k]) for k in range(3)], axis=1)


@pytest.fixture(scope="module")
def trained_path(tmp_path_factory):
    """A tiny SiS trained densely along the flight path (the simulated CSI decorrelates within centimetres)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        X, m, y = world_samples(GRID, along(SQUARE, 0.03), preprocess_stream, 12)
        Xv, mv, yv = world_samples(GRID, along(SQUARE, 0.09, shift=0.015), preprocess_stream, 6)
        config = TrainConfig(epochs=12, lr=1e-2, batch_size=32, f_h=32, hidden=32, moddrop_prob=0.2,
                             share_levels=(1.0,), progress=False, patience_steps=None, min_steps=0)
        trained = train_model("sis-resnet", X, m, y, Xv, mv, yv, config)
    finally:
        torch.set_num_threads(threads)
    return trained, save_checkpoint(trained, tmp_path_factory.mktemp("live") / "tiny.pt")


def split(text: str) -> tuple[list[dict], list[dict]]:
    rows = [json.loads(line) for line in text.splitlines()]  # every line is one JSON object
    return [r for r in rows if "event" not in r], [r for r in rows if "event" in r]


def test_causal_stream_equals_batch_causal_preprocessing():
    world = CsiWorld(GRID, WorldSettings(first_word_invalid_probability=0.0, burst_start_probability=0.03,
                                         loss_probability=0.0))
    rng = np.random.default_rng(3)
    n = 300
    pos = np.linspace([3.0, 3.0, 1.0], [3.4, 3.2, 1.3], n)
    frames = world.frame_list(2, pos, np.arange(n) / 50.0, list(range(n)), rng)
    amp = np.array([np.abs(f.csi) for f in frames])
    agc, fft = np.array([f.agc_gain for f in frames], float), np.array([f.fft_gain for f in frames], float)
    want, keep, info = preprocess_stream(amp, agc, fft, Preprocess(causal=True))
    assert info["frames_dropped"]["burst"] > 0  # the bursts really exercise the outlier path
    stream = _Stream(2, Preprocess(causal=True), 0.0, outlier_window=25)  # batch's window, to compare
    got = [stream.clean(f) for f in frames]
    assert [g is not None for g in got] == list(keep)
    np.testing.assert_allclose(np.array([g for g in got if g is not None]), want[keep], rtol=1e-9)


def test_hovering_drone_live_matches_offline_prediction(trained_path, tmp_path):
    """Over UDP, causal and in real time, the positions equal what the model gives offline for that point."""
    trained, path = trained_path
    point = along(SQUARE, 0.03)[10:11]
    Xs, ms, ys = world_samples(GRID, point, preprocess_stream, 50, seed=0)
    offline = np.median(np.linalg.norm(trained.predict(Xs, ms) - ys, axis=1))
    out, rrd = io.StringIO(), tmp_path / "live.rrd"
    stats = run_live(path, duration_s=1.5, grid=GRID, out=out, rerun_path=rrd, path=point, drone="kinematic")
    positions, events = split(out.getvalue())
    assert not events
    assert len(positions) == stats.positions == stats.anchor_frames == stats.frames_in[1]  # none left behind
    assert stats.frames_in[1] >= 0.9 * 1.5 * 50
    assert all(p["anchor"] == 1 and p["truth"] == pytest.approx(list(point[0])) for p in positions)
    assert np.mean([len(p["sensors"]) == 3 for p in positions]) > 0.5
    live = np.median([p["error_m"] for p in positions if p["x"] is not None])
    assert abs(live - offline) < 0.05, (live, offline)
    assert 0 < stats.summary()["latency_p50_ms"] <= stats.summary()["latency_p99_ms"]  # measured (bench: the figures)
    from rerun.chunk import RrdReader

    assert RrdReader(rrd).recordings()


def test_moving_drone_with_a_silent_sensor(trained_path):
    clock = SimClock(speed=1.0)
    t0 = clock.now()
    plan = FaultPlan(silent_sensors={1: [(t0 + 1.0, t0 + 2.0)]})
    out = io.StringIO()
    stats = run_live(trained_path[1], duration_s=3.0, grid=GRID, out=out, path=SQUARE, drone="kinematic",
                     speed=SPEED, clock=clock, faults=plan)
    positions, events = split(out.getvalue())
    assert [(e["event"], e["sensor"]) for e in events] == [("sensor_lost", 1), ("sensor_back", 1)]
    lost, back = events[0]["time"], events[1]["time"]
    assert t0 + 1.0 < lost < t0 + 1.5 and t0 + 2.0 <= back < t0 + 2.2
    gap = [p for p in positions if lost < p["time"] < back - 0.05]
    assert len(gap) >= 0.8 * 50 * (back - lost - 0.05)  # positions keep coming without sensor 1
    assert all(p["anchor"] == 2 and 1 not in p["sensors"] for p in gap)
    assert np.mean([p["x"] is not None for p in gap]) > 0.95
    after = [p for p in positions if p["time"] > back + 0.1]
    assert after and all(p["anchor"] == 1 for p in after)
    assert len(positions) == stats.positions == stats.anchor_frames
    assert stats.anchor_frames == stats.frames_in[1] + len([p for p in positions if p["anchor"] == 2])
    placed = [p for p in positions if p["x"] is not None]
    est = np.array([[p["x"], p["y"], p["z"]] for p in placed])
    err = np.linalg.norm(est - np.array([p["truth"] for p in placed]), axis=1)
    assert np.median(err) < 0.6  # loose: a tiny model; the hover test checks the pipeline exactly
    assert np.ptp(est[:, 0]) > 0.1  # the estimate moves with the drone


def test_setup_errors_are_named(trained_path):
    trained, model_path = trained_path
    with pytest.raises(ValueError, match="expects 3 sensors"):
        LiveLocalizer(trained, [1, 2], 50.0)
    with pytest.raises(ValueError, match="real-time clock"):
        run_live(model_path, duration_s=0.1, grid=GRID, clock=SimClock(), out=io.StringIO())
    with pytest.raises(ValueError, match="drone must be"):
        run_live(model_path, duration_s=0.1, grid=GRID, drone="rocket", out=io.StringIO())
