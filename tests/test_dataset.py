"""Datasets from recordings: alignment, missing sensors, caching, and splits that never leak."""

from pathlib import Path

import numpy as np
import pytest

from collector.grid_file import load_grid
from collector.recording import read_runs
from collector.sim.direct import simulate_run
from localization.dataset import DatasetSettings, _nearest_unique, build_dataset, load_dataset
from localization.signal import Preprocess
from localization.splits import by_points, by_session, by_time, subsample

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    grid = load_grid(ROOT / "grids" / "quick.yaml")
    return [simulate_run(grid, out, session=s, seed=1, frames=60, name=f"s{s}") for s in (0, 1)]


def test_nearest_unique_pairs_each_frame_once():
    anchor = np.array([0.00, 0.02, 0.04, 0.06])
    other = np.array([0.003, 0.021, 0.0215, 0.09])
    pick = _nearest_unique(anchor, other, tol=0.01)
    # 0.021 is closest to 0.02; 0.0215 may not be reused for 0.02 and is too far from 0.04; 0.09 too far.
    assert pick.tolist() == [0, 1, -1, -1]


def test_build_dataset_shapes_labels_and_missing_sensor(runs):
    frames = read_runs(runs[:1])
    drop = (frames.sensor_id == 2) & (frames.point_id == frames.point_id.min())
    ds = build_dataset(frames.select(~drop))
    assert ds.X.shape[1:] == (3, 52) and ds.sensor_ids == (1, 2, 3)
    first = ds.point_id == frames.point_id.min()
    assert first.any() and not ds.mask[first, 1].any()  # sensor 2 marked missing there...
    assert (ds.X[first, 1] == 0).all()  # ...its row zero, never silently filled with data
    assert ds.mask[~first].mean() > 0.9
    # Labels are the measured pose: near the target, close to the truth.
    assert np.abs(ds.y - ds.target).max() < 0.05
    assert np.median(np.linalg.norm(ds.y - ds.truth, axis=1)) < 0.01
    assert ds.info["dac_applied"] == ["absolute"]


def test_dac_off_and_cache(runs):
    off = load_dataset(runs[:1], DatasetSettings(preprocess=Preprocess(dac="off", hampel=False)))
    on = load_dataset(runs[:1])
    assert off.info["dac_applied"] == ["off"] and on.info["dac_applied"] == ["absolute"]
    assert not np.allclose(off.X[:50], on.X[:50])
    again = load_dataset(runs[:1])  # from the cache
    assert np.array_equal(again.X, on.X) and again.info["samples"] == on.info["samples"]
    # A damaged cache is rebuilt, not trusted.
    for f in (runs[0] / "cache").glob("*.npz"):
        f.write_bytes(b"garbage")
    assert np.array_equal(load_dataset(runs[:1]).X, on.X)


def test_subcarrier_selection(runs):
    ds = load_dataset(runs[:1], DatasetSettings(subcarriers=(-26, -1, 1, 26)))
    assert ds.X.shape[2] == 4 and ds.subcarriers == (-26, -1, 1, 26)
    with pytest.raises(ValueError, match="not valid LLTF"):
        load_dataset(runs[:1], DatasetSettings(subcarriers=(0,)))


def test_splits_never_leak(runs):
    ds = load_dataset(runs)
    s = by_session(ds)
    assert set(ds.session[s.test]) == {1} and set(ds.session[s.train]) | set(ds.session[s.val]) == {0}
    assert not set(s.train) & set(s.val)
    p = by_points(ds, test_share=0.25, seed=3)
    test_points = set(ds.point_id[p.test])
    assert test_points and not test_points & (set(ds.point_id[p.train]) | set(ds.point_id[p.val]))
    t = by_time(ds)
    for run in (0, 1):
        for pid in np.unique(ds.point_id):
            g = lambda idx, run=run, pid=pid: idx[(ds.run[idx] == run) & (ds.point_id[idx] == pid)]  # noqa: E731
            assert ds.t[g(t.train)].max() < ds.t[g(t.val)].min() <= ds.t[g(t.val)].max() < ds.t[g(t.test)].min()
    sub = subsample(s.train, 0.25, seed=0)
    assert len(sub) == round(0.25 * len(s.train)) and set(sub) <= set(s.train)
    with pytest.raises(ValueError, match="at least two sessions"):
        by_session(ds.subset(np.flatnonzero(ds.session == 0)))
