"""Importers: authors' npy and raw esp-csi logs -> recordings that read back to the same amplitudes and labels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _paths import CSI_FIXTURES

from collector.csi.frame import ESP_CSI_C6
from collector.csi.parse import format_line, parse_lines
from collector.recording import read_run
from localization.import_esp import import_esp_csi
from localization.import_grid import ImporterError, synthesize_grid
from localization.import_log import rate_from_timestamps
from localization.importers import import_npy, iq_from_amplitude

FIXTURES = CSI_FIXTURES
HT40, TOOL = FIXTURES / "esp-csi_classic_ht40.csv", FIXTURES / "esp32-csi-tool_example.csv"
POINTS = np.array([(x, y, z) for x in (0.5, 1.0, 2.0) for y in (0.5, 1.5) for z in (0.75, 1.05)])


def authors_files(tmp_path: Path, n: int = 240, seed: int = 0) -> tuple[Path, Path, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    iq = rng.integers(-25, 26, size=(n, 3, 51, 2))
    amp = np.sqrt((iq.astype(np.float64) ** 2).sum(-1))
    lab = np.repeat(POINTS[rng.integers(0, len(POINTS), n)][:, None, :], 3, axis=1)
    data, labels = tmp_path / "train_data.npy", tmp_path / "train_label.npy"
    np.save(data, amp)
    np.save(labels, lab)
    return data, labels, amp, lab


def test_iq_from_amplitude_round_trips_every_int8_pair_and_picks_nearest_otherwise():
    i, q = np.meshgrid(np.arange(-128, 128), np.arange(-128, 128))
    amp = np.hypot(i, q).ravel()
    re, im, err = iq_from_amplitude(amp)
    assert re.dtype == np.int8 and im.dtype == np.int8
    np.testing.assert_allclose(np.hypot(re.astype(float), im.astype(float)), amp, atol=1e-9)
    assert err < 1e-9
    odd = np.random.default_rng(1).uniform(0, 40, 500)
    re, im, err = iq_from_amplitude(odd)
    got = np.hypot(re.astype(float), im.astype(float))
    best = np.abs(np.unique(amp)[None, :] - odd[:, None]).min(axis=1)  # brute force nearest int8 magnitude
    np.testing.assert_allclose(np.abs(got - odd), best, atol=1e-12)
    assert err == pytest.approx(best.max())


def test_import_npy_round_trips_amplitudes_and_labels(tmp_path):
    data, labels, amp, lab = authors_files(tmp_path)
    out = import_npy(data, labels, tmp_path / "runs" / "authors_s0", session=2, rate_hz=50.0)
    run = read_run(out)
    f = run.frames
    assert len(f) == amp.shape[0] * 3
    k, s = f.seq, f.sensor_id - 1
    back = np.abs(f.csi.astype(np.complex128))
    np.testing.assert_allclose(back[:, :51], amp[k, s], atol=1e-6)
    assert np.all(back[:, 51] == 0)  # +26 is not in the data
    np.testing.assert_array_equal(f.pose, lab[k, s])
    np.testing.assert_allclose(f.target, lab[k, s], atol=1e-6)
    assert f.pose_valid.all() and f.in_tolerance.all() and np.isnan(f.truth).all()
    assert np.isnan(f.agc_gain).all() and np.isnan(f.fft_gain).all()
    np.testing.assert_allclose(f.host_time, k / 50.0)
    assert set(f.session) == {2}
    # one point per unique position; every frame of a point carries that point's position
    assert len(run.meta["progress"]["done"]) == len(np.unique(lab[:, 0], axis=0))
    for pid in np.unique(f.point_id):
        assert len(np.unique(f.pose[f.point_id == pid], axis=0)) == 1
    assert run.grid.points == (4, 2)  # x step 0.5 m: 0.5, 1.0, (1.5), 2.0
    assert run.grid.heights == (0.75, 1.05)
    imp = run.meta["importer"]
    assert imp["valid_subcarriers"] == 51 and imp["max_amplitude_error"] < 1e-9
    assert "valid_subcarriers: 51" in run.meta["notes"]
    assert all(s["positions_known"] is False for s in run.meta["sensors"])
    assert [s["id"] for s in run.meta["sensors"]] == [1, 2, 3]


def test_import_npy_frames_of_one_sample_share_host_time(tmp_path):
    data, labels, _, _ = authors_files(tmp_path, n=30)
    f = read_run(import_npy(data, labels, tmp_path / "r")).frames
    for k in np.unique(f.seq):
        t = f.host_time[f.seq == k]
        assert len(t) == 3 and np.all(t == t[0])


@pytest.mark.parametrize("shape_data, shape_label, needle", [
    ((10, 3, 50), (10, 3, 3), "train_data.npy: shape must be (N, 3, 51) (got (10, 3, 50))"),
    ((10, 3, 51), (10, 3), "train_label.npy: shape must be (N, 3, 3) (got (10, 3))"),
    ((10, 3, 51), (9, 3, 3), "has 10 samples but"),
])
def test_import_npy_shape_errors_name_the_file_and_shape(tmp_path, shape_data, shape_label, needle):
    np.save(tmp_path / "train_data.npy", np.ones(shape_data))
    np.save(tmp_path / "train_label.npy", np.ones(shape_label))
    with pytest.raises(ImporterError) as e:
        import_npy(tmp_path / "train_data.npy", tmp_path / "train_label.npy", tmp_path / "out")
    assert needle in str(e.value)
    assert not (tmp_path / "out").exists()


def test_import_npy_rejects_nan_and_inconsistent_labels(tmp_path):
    data, labels, amp, lab = authors_files(tmp_path, n=20)
    bad = amp.copy()
    bad[3, 1, 7] = np.nan
    np.save(data, bad)
    with pytest.raises(ImporterError, match=r"train_data.npy: 1 NaN/inf values \(first at index \(3, 1, 7\)\)"):
        import_npy(data, labels, tmp_path / "out")
    np.save(data, amp)
    lab = lab.copy()
    lab[5, 2, 0] += 0.5
    np.save(labels, lab)
    with pytest.raises(ImporterError, match="sample 5 has different positions per sensor"):
        import_npy(data, labels, tmp_path / "out")


def test_synthesized_grid_holds_every_position_and_refuses_what_it_cannot():
    grid = synthesize_grid(POINTS, "g", [1, 2, 3], 50.0, 10, "test")
    xyz = {tuple(np.round(t.xyz, 6)) for t in grid.targets()}
    assert {tuple(p) for p in POINTS} <= xyz
    assert grid.geofence.contains(POINTS.min(0)) and grid.room.ceiling >= 2.5
    # an hour of frames at one position (a 90 MB log): imported whole, the grid asks what a flight may capture
    assert synthesize_grid(POINTS, "g", [1], 50.0, 180_000, "test").capture.frames == 300 * 50
    with pytest.raises(ImporterError, match="outside the room frame"):
        synthesize_grid(np.array([[-1.0, 0.0, 1.0]]), "g", [1], 50.0, 1, "labels.npy")
    with pytest.raises(ImporterError, match="x positions need a lattice of 10002 points"):
        synthesize_grid(np.array([[0.0, 0, 1], [1.0001, 0, 1], [1.0, 0, 1]]), "g", [1], 50.0, 1, "labels.npy")


def test_rate_from_timestamps():
    assert rate_from_timestamps(np.arange(0, 2_000_000, 20_000)) == pytest.approx(50.0)
    assert rate_from_timestamps(np.array([5, 3, 9])) is None  # not a clock
    assert rate_from_timestamps(np.array([1, 2, 3])) is None  # 1 MHz: not microsecond frames


def _parsed(path: Path):
    batch, _ = parse_lines(path.read_bytes())
    return batch


def _counts(run_dir: Path) -> dict[tuple[float, float, float, int], int]:
    f = read_run(run_dir).frames
    keys = [(*np.round(p, 4).tolist(), int(s)) for p, s in zip(f.pose, f.sensor_id, strict=True)]
    out: dict = {}
    for k in keys:
        out[tuple(k)] = out.get(tuple(k), 0) + 1
    return out


def test_import_esp_csi_fixtures_two_positions_two_sensors_and_repeated_imports(tmp_path):
    ht40, tool = _parsed(HT40), _parsed(TOOL)
    out = tmp_path / "lab_s0"
    import_esp_csi([HT40, TOOL], (1.0, 1.0, 1.0), out)  # sensors 1, 2 by file order
    assert _counts(out) == {(1.0, 1.0, 1.0, 1): len(ht40), (1.0, 1.0, 1.0, 2): len(tool)}
    import_esp_csi([TOOL], (1.5, 2.0, 1.2), out, sensor=1)  # new position: grid grows, run rebuilt
    import_esp_csi([HT40], (1.5, 2.0, 1.2), out, sensor=2)  # same position, another sensor
    import_esp_csi([TOOL], (1.0, 1.0, 1.0), out, sensor=2)  # same sensor again: frames added
    assert _counts(out) == {(1.0, 1.0, 1.0, 1): len(ht40), (1.0, 1.0, 1.0, 2): 2 * len(tool),
                            (1.5, 2.0, 1.2, 1): len(tool), (1.5, 2.0, 1.2, 2): len(ht40)}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lab_s0"]  # no staging folders left
    run = read_run(out)
    f = run.frames
    assert len(run.meta["progress"]["done"]) == 2
    np.testing.assert_allclose(f.target, f.pose, atol=1e-6)
    # CSI read back equals what the parser decoded, NaN where the first word is invalid
    sel = (f.sensor_id == 2) & (f.pose[:, 0] == 1.5)
    np.testing.assert_array_equal(f.csi[sel], ht40.csi)
    sel = (f.sensor_id == 1) & (f.pose[:, 0] == 1.5)
    np.testing.assert_array_equal(f.csi[sel], tool.csi)  # NaN compares equal in assert_array_equal
    # sensors at a point are paired by index: the k-th frame of each has the same host time
    at = f.pose[:, 0] == 1.0
    t1, t2 = np.sort(f.host_time[at & (f.sensor_id == 1)]), np.sort(f.host_time[at & (f.sensor_id == 2)])
    n = min(len(t1), len(t2))
    np.testing.assert_allclose(t1[:n], t2[:n])
    assert np.all(np.diff(t2) > 0)  # the repeated import continues after the first one
    reports = run.meta["importer"]["imports"]
    assert [r["frames"] for r in reports] == [len(ht40), len(tool), len(tool), len(ht40), len(tool)]
    assert all(r["stats"]["parsed"] == r["frames"] and r["stats"]["headers"] == 1 for r in reports)
    assert run.meta["importer"]["points"]["1.0000,1.0000,1.0000"]["rate_hz"] == pytest.approx(
        rate_from_timestamps(ht40.timestamp))
    assert run.meta["csi"]["source_format"] == "csi-tool,esp-csi"


def test_import_esp_csi_rebuilds_raw_the_recording_cannot_decode(tmp_path):
    ht40 = _parsed(HT40)
    c6 = tmp_path / "c6.log"
    c6.write_text("boot noise\n" + "\n".join(format_line(ht40[i], ESP_CSI_C6) for i in range(20)) + "\n")
    want, stats = parse_lines(c6.read_bytes())
    out = import_esp_csi([c6], (0.5, 0.5, 1.0), tmp_path / "c6run", sensor=3, rate_hz=20.0)
    run = read_run(out)
    np.testing.assert_array_equal(run.frames.csi, want.csi)
    np.testing.assert_allclose(run.frames.host_time, np.arange(20) / 20.0)
    report = run.meta["importer"]["imports"][0]
    assert report["raw_rebuilt"] == 20 and report["stats"]["not_csi"] == stats.not_csi >= 1


def test_import_esp_csi_errors(tmp_path):
    with pytest.raises(ImporterError, match="nope.csv: file not found"):
        import_esp_csi([tmp_path / "nope.csv"], (1, 1, 1), tmp_path / "r")
    junk = tmp_path / "junk.log"
    junk.write_text("hello\nworld\n")
    with pytest.raises(ImporterError, match="junk.log: no usable CSI lines"):
        import_esp_csi([junk], (1, 1, 1), tmp_path / "r")
    import_esp_csi([TOOL], (1, 1, 1), tmp_path / "r", session=0)
    with pytest.raises(ImporterError, match="the run is session 0, not 1"):
        import_esp_csi([TOOL], (1, 1, 1), tmp_path / "r", session=1)


def test_import_esp_csi_recovers_from_a_crash_between_the_folder_renames(tmp_path):
    out = tmp_path / "lab"
    import_esp_csi([TOOL], (1.0, 1.0, 1.0), out, sensor=1)
    staged = tmp_path / "lab.rebuild" / "lab"  # what _rebuild leaves when killed after `out.rename(old)`
    staged.parent.mkdir()
    out.rename(staged)
    (tmp_path / "lab.old").mkdir()
    import_esp_csi([TOOL], (1.0, 1.0, 1.0), out, sensor=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lab"]
    assert _counts(out) == {(1.0, 1.0, 1.0, 1): 60, (1.0, 1.0, 1.0, 2): 60}
