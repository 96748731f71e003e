import numpy as np
import pytest

from localization.signal import (
    ABSOLUTE_REFERENCE_DB,
    Preprocess,
    compensate,
    fill_missing,
    frame_outlier_flags,
    frame_outliers,
    gain_baseline,
    gain_db,
    hampel,
    preprocess_stream,
)


def test_gain_db_quarter_db_fft_steps():
    assert gain_db(57, -52) == pytest.approx(44.0)
    np.testing.assert_allclose(gain_db(np.array([60, 50]), np.array([-48, 4])), [48.0, 51.0])


def test_compensate_absolute_hand_values():
    amp = np.array([[10.0, 20.0], [10.0, 20.0]])
    out, info = compensate(amp, np.array([57, 60]), np.array([-52, -48]), "absolute")
    assert ABSOLUTE_REFERENCE_DB == 44.0
    np.testing.assert_allclose(out[0], [10.0, 20.0])  # 44 dB = the reference: unchanged
    np.testing.assert_allclose(out[1], np.array([10.0, 20.0]) * 0.6309573445, rtol=1e-9)  # 48 dB: -4 dB
    assert info["applied"] and info["mode"] == "absolute" and info["reference_db"] == 44.0
    # the paper's unscaled form times the documented constant
    np.testing.assert_allclose(out[1], amp[1] / 10 ** (48 / 20) * 10 ** (44 / 20))


def test_compensate_baseline_hand_values():
    amp = np.ones((3, 4))
    agc, fft = np.array([50.0, 52.0, 54.0]), np.array([-40.0, -40.0, -48.0])
    assert gain_baseline(agc, fft) == (52.0, -40.0)
    out, info = compensate(amp, agc, fft, "baseline")
    assert info["baseline"] == (52.0, -40.0)
    np.testing.assert_allclose(out[:, 0], [10 ** (2 / 20), 1.0, 1.0])  # frame 2: +2 dB agc, -2 dB fft
    out2, info2 = compensate(amp, agc, fft, "baseline", baseline=(50.0, -40.0))
    np.testing.assert_allclose(out2[:, 0], [1.0, 10 ** (-2 / 20), 10 ** (-2 / 20)])  # 4 dB agc, -2 dB fft
    assert info2["baseline"] == (50.0, -40.0)


def test_baseline_uses_only_first_50_packets():
    agc = np.r_[np.full(50, 40.0), np.full(100, 60.0)]
    fft = np.zeros(150)
    assert gain_baseline(agc, fft) == (40.0, 0.0)


@pytest.mark.parametrize(
    "agc, fft, mode, on_sensor",
    [(None, None, "absolute", False), (np.full(3, np.nan), np.full(3, np.nan), "baseline", False),
     (np.full(3, 57.0), np.full(3, -52.0), "absolute", True), (np.full(3, 70.0), np.full(3, 0.0), "off", False)],
)
def test_compensate_noop(agc, fft, mode, on_sensor):
    amp = np.arange(12.0).reshape(3, 4)
    out, info = compensate(amp, agc, fft, mode, compensated_on_sensor=on_sensor)
    np.testing.assert_array_equal(out, amp)
    assert not info["applied"] and info["reason"]


def test_compensate_partial_missing_gain_gives_nan_frame_and_bad_mode_raises():
    out, info = compensate(np.ones((3, 2)), np.array([57.0, np.nan, 57.0]), np.full(3, -52.0), "absolute")
    assert np.isnan(out[1]).all() and np.isfinite(out[[0, 2]]).all() and info["n_missing_gain"] == 1
    with pytest.raises(ValueError, match="mode"):
        compensate(np.ones((3, 2)), np.ones(3), np.ones(3), "relative")
    with pytest.raises(ValueError, match="shape"):
        compensate(np.ones((3, 2)), np.ones(4), np.ones(4), "absolute")


def test_hampel_hand_example_replaces_spike_only():
    x = np.array([1.0, 2.0, 3.0, 100.0, 5.0, 6.0, 7.0])
    filtered, mask = hampel(x[:, None], window=1, n_sigmas=3.0)
    # window [3, 100, 5]: median 5, MAD 2 -> threshold 3 * 1.4826 * 2 = 8.9 < 95
    np.testing.assert_array_equal(filtered[:, 0], [1, 2, 3, 5, 5, 6, 7])
    np.testing.assert_array_equal(mask[:, 0], [False, False, False, True, False, False, False])


def test_hampel_per_subcarrier_and_sensor_shapes():
    rng = np.random.default_rng(0)
    x = 10 + 0.1 * rng.standard_normal((40, 3, 5))
    x[20, 1, 2] = 50.0
    filtered, mask = hampel(x, window=3, n_sigmas=4.0)
    assert filtered.shape == x.shape and mask.shape == x.shape
    assert mask[20, 1, 2]
    assert np.abs(filtered - 10).max() < 1.0
    assert filtered[20, 1, 2] == pytest.approx(np.median(x[17:24, 1, 2]))
    np.testing.assert_array_equal(filtered[~mask], x[~mask])


def test_hampel_causal_uses_no_future_samples():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((60, 4))
    x[[10, 40], 1] = 30.0
    before, mask_before = hampel(x, window=2, causal=True)
    y = x.copy()
    y[30:] = rng.standard_normal((30, 4)) * 100  # rewrite the future
    after, mask_after = hampel(y, window=2, causal=True)
    np.testing.assert_array_equal(before[:30], after[:30])
    np.testing.assert_array_equal(mask_before[:30], mask_after[:30])
    assert mask_before[10, 1]
    # a spike in the last sample (no future at all) is still caught: past window [3, 4, 5, 6, 100]
    f, m = hampel(np.array([[1.0], [2.0], [3.0], [4.0], [5.0], [6.0], [100.0]]), window=2, causal=True)
    assert m[-1, 0] and f[-1, 0] == 5.0


def test_hampel_keeps_nan_and_rejects_bad_window():
    x = np.ones((10, 2))
    x[4, 0] = np.nan
    f, m = hampel(x, window=2)
    assert np.isnan(f[4, 0]) and not m.any()
    with pytest.raises(ValueError, match="window"):
        hampel(x, window=0)


def _stream(T=200, f=52, seed=0):
    rng = np.random.default_rng(seed)
    return 12 + rng.standard_normal((T, f))


def test_frame_outliers_catch_burst_clip_and_invalid():
    amp = _stream()
    amp[100] *= 4.0  # interference burst
    amp[70] = np.nan  # all invalid
    amp[:, 1] = np.nan  # first_word_invalid subcarrier in every frame: not a reason to drop
    raw = np.random.default_rng(2).integers(-20, 21, size=(200, 104)).astype(np.int8)
    raw[50, :30] = 127
    raw[51, :3] = -128  # a few saturated values are tolerated
    flags = frame_outlier_flags(amp, raw=raw)
    assert np.flatnonzero(flags["burst"]).tolist() == [100]
    assert np.flatnonzero(flags["clipped"]).tolist() == [50]
    assert np.flatnonzero(flags["invalid"]).tolist() == [70]
    mask = frame_outliers(amp, clip_fraction=(raw == 127).mean(axis=1))
    assert np.flatnonzero(mask).tolist() == [50, 70, 100]


def test_frame_outliers_leave_a_slow_drift_alone():
    amp = _stream() * np.linspace(1.0, 3.0, 200)[:, None]  # drone moving away: slow energy change
    assert not frame_outliers(amp).any()


def test_fill_missing():
    amp = np.array([[1.0, np.nan, 3.0], [2.0, np.nan, np.nan], [3.0, np.nan, 5.0]])
    out = fill_missing(amp)
    np.testing.assert_array_equal(out[:, 0], [1, 2, 3])
    np.testing.assert_array_equal(out[:, 2], [3, 4, 5])  # median of its column
    assert np.isfinite(out).all()


def test_preprocess_stream_all_steps():
    amp = _stream(seed=3)
    amp[100] *= 4.0
    amp[150, 7] = 60.0
    amp[:, 0] = np.nan
    agc, fft = np.full(200, 60.0), np.full(200, -48.0)  # 48 dB: 4 dB above the reference
    out, keep, info = preprocess_stream(amp, agc, fft, Preprocess())
    assert np.isfinite(out).all() and out.shape == amp.shape
    assert not keep[100] and keep.sum() == 199
    assert info["dac"]["applied"] and info["hampel_replaced"] >= 1
    assert abs(out[150, 7] - 12 * 10 ** (-4 / 20)) < 2.0  # spike gone, values scaled by -4 dB


def test_preprocess_stream_steps_switch_off():
    amp = _stream(seed=4)
    amp[150, 7] = 60.0
    agc, fft = np.full(200, 60.0), np.full(200, -48.0)
    off = Preprocess(dac="off", hampel=False, frame_outliers=False)
    out, keep, info = preprocess_stream(amp, agc, fft, off)
    np.testing.assert_array_equal(out, amp)
    assert keep.all() and not info["dac"]["applied"]
    dac_only, _, _ = preprocess_stream(amp, agc, fft, Preprocess.ablation("dac"))
    np.testing.assert_allclose(dac_only, amp * 10 ** (-4 / 20))
    hampel_only, _, _ = preprocess_stream(amp, agc, fft, Preprocess.ablation("hampel"))
    assert hampel_only[150, 7] < 20 and np.abs(hampel_only - amp).max() > 0
    on_sensor, _, info = preprocess_stream(amp, agc, fft, Preprocess.ablation("dac"), compensated_on_sensor=True)
    np.testing.assert_array_equal(on_sensor, amp)


def test_preprocess_settings_validate():
    assert Preprocess.ablation("both") == Preprocess(dac="absolute", hampel=True)
    none = Preprocess.ablation("none")
    assert none.dac == "off" and not none.hampel and not none.frame_outliers  # raw frames, every one kept
    assert Preprocess.ablation("hampel").frame_outliers and Preprocess.ablation("hampel").dac == "off"
    with pytest.raises(ValueError, match="ablation"):
        Preprocess.ablation("all")
    with pytest.raises(ValueError, match="dac"):
        Preprocess(dac="relative")
