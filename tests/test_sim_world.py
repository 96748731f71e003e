"""The simulated CSI world: AGC hides path loss, compensation restores it, impairments match settings."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from collector.csi.frame import CsiFrame
from collector.grid_file import load_grid
from collector.sim.agc import AgcSettings, compensation
from collector.sim.channel import (
    SPEED_OF_LIGHT,
    Antennas,
    Room,
    centre_frequency_hz,
    channel_response,
    subcarrier_frequencies_hz,
)
from collector.sim.world import CsiWorld, WorldSettings

GRID = load_grid(Path(__file__).resolve().parents[1] / "grids" / "5x5.yaml")
SENSOR = GRID.room.sensors[0]


def _hover(n: int, point=(3.0, 3.0, 1.2)) -> tuple[np.ndarray, np.ndarray]:
    return np.tile(point, (n, 1)), np.arange(n) / 50.0


def _comp_amp(out: dict) -> np.ndarray:
    return np.abs(out["csi"][:, 2:]) * compensation(out["agc_gain"], out["fft_gain"])[:, None]


def test_shapes_dtypes_and_csi_is_the_raw_values():
    n = 500
    out = CsiWorld(GRID).frames(SENSOR.id, *_hover(n), np.random.default_rng(0))
    assert out["raw"].shape == (n, 104) and out["raw"].dtype == np.int8
    assert out["csi"].shape == (n, 52) and out["csi"].dtype == np.complex64
    for key, dtype in (("agc_gain", np.uint8), ("fft_gain", np.int8), ("rssi", np.int8),
                       ("noise_floor", np.int8), ("first_word_invalid", bool), ("lost", bool)):
        assert out[key].shape == (n,) and out[key].dtype == dtype, key
    valid = ~out["first_word_invalid"]
    raw = out["raw"].astype(np.float32)
    np.testing.assert_array_equal(out["csi"][valid].real, raw[valid, 1::2])  # imaginary first, then real
    np.testing.assert_array_equal(out["csi"][valid].imag, raw[valid, 0::2])
    bad = out["first_word_invalid"]
    assert np.all(np.isnan(out["csi"][bad, :2])) and not np.any(np.isnan(out["csi"][bad, 2:]))


def test_agc_hides_path_loss_and_compensation_restores_it():
    world = CsiWorld(GRID)
    rng = np.random.default_rng(1)
    # Walk away from sensor 1 along the diagonal at 1.2 m, 40 frames per stop.
    stops = np.linspace(0.0, 1.0, 12)[:, None] * (np.array([6.2, 6.2, 1.2]) - [0.9, 0.9, 1.2]) + [0.9, 0.9, 1.2]
    dist, raw_db, comp_db = [], [], []
    for p in stops:
        out = world.frames(SENSOR.id, *_hover(40, p), rng)
        ok = ~out["lost"]
        dist.append(np.linalg.norm(p - SENSOR.position))
        raw_db.append(20 * np.log10(np.median(np.abs(out["csi"][ok, 2:]).mean(1))))
        comp_db.append(20 * np.log10(np.median(_comp_amp(out)[ok].mean(1))))
    logd = np.log10(dist)
    raw_slope, comp_slope = np.polyfit(logd, raw_db, 1)[0], np.polyfit(logd, comp_db, 1)[0]
    assert comp_slope < -20.0  # at least free-space loss (the antenna pattern adds to it)
    assert abs(raw_slope) < 0.2 * abs(comp_slope)
    assert np.corrcoef(logd, comp_db)[0, 1] < -0.95
    assert np.ptp(raw_db) < 4.0 < 15.0 < np.ptp(comp_db)


def test_compensated_amplitude_is_proportional_to_true_channel():
    s = WorldSettings(burst_start_probability=0.0, first_word_invalid_probability=0.0)
    world = CsiWorld(GRID, s)
    rng = np.random.default_rng(2)
    pos = rng.uniform([1.0, 1.0, 0.75], [6.0, 6.0, 1.95], (300, 3))
    times = np.arange(300) / 50.0
    out = world.frames(SENSOR.id, pos, times, rng)
    true = np.abs(world.field(SENSOR.id, pos, times)).mean(1)  # noise-free, same fading
    ratio = np.abs(out["csi"]).mean(1) * compensation(out["agc_gain"], out["fft_gain"]) / true
    expected = 10 ** (s.agc.adc_offset_db / 20)
    assert np.median(ratio) == pytest.approx(expected, rel=0.03)
    assert np.std(ratio / expected) < 0.05  # the true |H| spans > 20 dB here
    assert 20 * np.log10(true.max() / true.min()) > 10.0


def test_gains_rssi_noise_floor_in_realistic_ranges():
    world = CsiWorld(GRID)
    rng = np.random.default_rng(3)
    pos = rng.uniform([1.0, 1.0, 0.75], [6.0, 6.0, 1.95], (2000, 3))
    out = world.frames(SENSOR.id, pos, np.arange(2000) / 50.0, rng)
    assert -95 <= out["rssi"].min() and out["rssi"].max() <= -25
    assert -62 <= np.median(out["rssi"]) <= -52  # real S3 logs: about -57 dBm
    near = np.abs(out["rssi"].astype(int) + 57) <= 1
    assert near.sum() > 20
    agc, fft = out["agc_gain"][near].astype(int), out["fft_gain"][near].astype(int)
    assert 52 <= np.percentile(agc, 5) and np.percentile(agc, 95) <= 62
    assert -66 <= np.percentile(fft, 5) and np.percentile(fft, 95) <= -46
    assert np.all((out["noise_floor"] <= -88) & (out["noise_floor"] >= -100))
    amp = np.abs(out["csi"][:, 2:])
    assert 11.0 < amp.mean() < 16.0  # real S3: mean 13.4


def test_int8_clipping_is_rare_but_possible():
    rng = np.random.default_rng(4)
    pos, times = _hover(20_000, (2.0, 2.5, 1.0))
    raw = CsiWorld(GRID).frames(SENSOR.id, pos, times, rng)["raw"]
    clipped = np.mean((raw == 127) | (raw == -128))
    assert clipped < 1e-3
    loud = WorldSettings(burst_start_probability=0.2, burst_power_db=(28.0, 32.0))
    raw = CsiWorld(GRID, loud).frames(SENSOR.id, pos[:2000], times[:2000], rng)["raw"]
    assert np.any((raw == 127) | (raw == -128))


def test_deterministic_given_seed_session_times_and_rng():
    pos, times = _hover(200)
    a = CsiWorld(GRID, WorldSettings(seed=7, session=2)).frames(2, pos, times, np.random.default_rng(5))
    b = CsiWorld(GRID, WorldSettings(seed=7, session=2)).frames(2, pos, times, np.random.default_rng(5))
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    c = CsiWorld(GRID, WorldSettings(seed=8, session=2)).frames(2, pos, times, np.random.default_rng(5))
    assert not np.array_equal(a["raw"], c["raw"])


def test_session_drift_changes_fingerprints_more_than_repeat_captures():
    base = WorldSettings(burst_start_probability=0.0, loss_probability=0.0)
    points = np.array([[2.0, 2.0, 1.0], [4.0, 3.0, 1.5], [3.0, 5.0, 0.8], [5.5, 5.5, 1.9]])
    rng = np.random.default_rng(6)

    def fingerprint(session: int) -> np.ndarray:
        world = CsiWorld(GRID, replace(base, session=session))
        return np.concatenate([np.median(_comp_amp(world.frames(3, *_hover(30, p), rng)), 0) for p in points])

    s0a, s0b, s1 = fingerprint(0), fingerprint(0), fingerprint(1)
    repeat = np.linalg.norm(s0a - s0b) / np.linalg.norm(s0a)
    drift = np.linalg.norm(s0a - s1) / np.linalg.norm(s0a)
    assert drift > 2 * repeat


def test_fast_fading_varies_with_time_only():
    world = CsiWorld(GRID)
    f1, f2 = world.fading(1, np.array([0.0, 0.02, 0.04])), world.fading(1, np.array([0.0, 0.02, 0.04]))
    np.testing.assert_array_equal(f1, f2)
    assert np.abs(f1[0] - f1[1]).max() > 1e-3
    assert 0.005 < np.std(np.abs(world.fading(1, np.arange(2000) / 50.0))) < 0.2


def test_loss_and_first_word_invalid_rates_match_settings():
    s = WorldSettings(loss_probability=0.1, first_word_invalid_probability=0.05)
    out = CsiWorld(GRID, s).frames(1, *_hover(20_000), np.random.default_rng(7))
    assert out["lost"].mean() == pytest.approx(0.1, abs=0.01)
    assert out["first_word_invalid"].mean() == pytest.approx(0.05, abs=0.007)


def test_impulsive_bursts_appear_as_spikes_on_a_few_subcarriers():
    pos, times = _hover(5000)

    def spikes(settings: WorldSettings) -> np.ndarray:
        amp = np.abs(CsiWorld(GRID, settings).frames(1, pos, times, np.random.default_rng(8))["csi"][:, 2:])
        med = np.median(amp, axis=0)
        return (amp > 3 * med + 5).sum(1)  # per-frame count of outlying subcarriers (Hampel's job)

    quiet = spikes(WorldSettings(burst_start_probability=0.0))
    noisy = spikes(WorldSettings(burst_start_probability=0.01))
    assert quiet.sum() == 0
    hit = noisy > 0
    assert 0.005 < hit.mean() < 0.1
    assert np.median(noisy[hit]) <= 9  # narrowband: a few subcarriers, not the whole frame


def test_frame_path_returns_a_csi_frame_or_none_when_lost():
    world = CsiWorld(GRID)
    f = world.frame(2, np.array([3.0, 3.0, 1.0]), 1.5, 42, np.random.default_rng(9))
    assert isinstance(f, CsiFrame)
    assert (f.sensor_id, f.seq, f.channel, f.fmt, f.compensated) == (2, 42, GRID.channel, "esp-radar", False)
    assert f.raw.shape == (104,) and f.csi.shape == (52,) and isinstance(f.agc_gain, int)
    gone = CsiWorld(GRID, WorldSettings(loss_probability=1.0))
    assert gone.frame(2, np.array([3.0, 3.0, 1.0]), 1.5, 43, np.random.default_rng(9)) is None
    with pytest.raises(ValueError, match="unknown sensor id 9"):
        world.frame(9, np.array([3.0, 3.0, 1.0]), 1.5, 44, np.random.default_rng(9))


def test_bad_settings_and_positions_fail_clearly():
    with pytest.raises(ValueError, match="loss_probability"):
        WorldSettings(loss_probability=1.5)
    with pytest.raises(ValueError, match="tracking"):
        AgcSettings(tracking=1.2)
    with pytest.raises(ValueError, match="inside the room"):
        CsiWorld(GRID).frames(1, np.array([[8.0, 3.0, 1.0]]), np.array([0.0]), np.random.default_rng(0))


def test_line_of_sight_only_room_matches_friis():
    room = Room((7.0, 7.0, 2.5), (300.0,) * 6, np.zeros((0, 3)), np.zeros(0))
    ant = Antennas(sensor_peak_dbi=0.0, sensor_exponent=0.0, drone_vertical_dip=0.0)
    sensor, drone = np.array([1.0, 1.0, 2.4]), np.array([[1.0, 4.0, 2.4]])
    h = channel_response(room, ant, sensor, np.array([0.0, 0.0, -1.0]), drone, 6)
    lam = SPEED_OF_LIGHT / subcarrier_frequencies_hz(6)
    np.testing.assert_allclose(np.abs(h[0]), lam / (4 * np.pi * 3.0), rtol=1e-4)
    # Phase advances by 2 pi df tau per subcarrier: tau = 10 ns here.
    step = np.angle(h[0, 1] / h[0, 0])
    assert step == pytest.approx(-2 * np.pi * 312_500 * 3.0 / SPEED_OF_LIGHT, abs=1e-4)
    assert centre_frequency_hz(6) == 2437e6


def test_vectorised_and_single_position_channel_agree():
    world = CsiWorld(GRID)
    s = world._sensor(1)
    pos = np.random.default_rng(10).uniform([1, 1, 0.5], [6, 6, 2], (40, 3))
    many = channel_response(world.room, world.settings.antennas, s.position, s.facing, pos, 6)
    one = np.concatenate([channel_response(world.room, world.settings.antennas, s.position, s.facing, p, 6)
                          for p in pos])
    np.testing.assert_allclose(many, one, rtol=0, atol=1e-5 * np.abs(many).max())
