"""From recordings to learning samples: X (N, S, f), mask (N, S), y (N, 3).

A *sample* is one frame per sensor, close in time, at one captured point. Per point, each sensor's
stream is cleaned first (DAC, frame outliers, Hampel over time: `localization.signal`), then the
sensors are aligned on the sensor with the most kept frames: every other sensor contributes the
frame nearest in host time within half a frame period, each frame used once. A sensor with no
such frame is marked missing in `mask` (its X row is 0 and must be ignored), never zero-filled
silently. Labels are the drone's measured pose (camera + ToF) averaged over the sample's frames;
samples whose pose is not valid are dropped. Built datasets are cached next to the recording,
keyed by the settings and the capture files, so a rebuild is quick.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from collector.atomic import atomic_write
from collector.csi.frame import LLTF_SUBCARRIERS
from collector.recording import Frames, read_runs
from localization.signal import Preprocess, preprocess_stream

DATASET_VERSION = 2  # 2: info carries rate_hz


@dataclass(frozen=True)
class DatasetSettings:
    preprocess: Preprocess = Preprocess()
    subcarriers: tuple[int, ...] | None = None  # subcarrier numbers (-26..26); None: all valid LLTF ones
    sensors: tuple[int, ...] | None = None  # sensor ids in X order; None: every sensor in the runs, sorted

    def key(self) -> str:
        return json.dumps({"v": DATASET_VERSION, **asdict(self)}, sort_keys=True)


@dataclass
class Dataset:
    X: np.ndarray  # (N, S, f) float32
    mask: np.ndarray  # (N, S) bool
    y: np.ndarray  # (N, 3) float32, measured pose (the labels)
    session: np.ndarray  # (N,)
    point_id: np.ndarray  # (N,)
    run: np.ndarray  # (N,) index into run_dirs
    t: np.ndarray  # (N,) host time of the anchor frame
    target: np.ndarray  # (N, 3) grid point the drone was sent to
    truth: np.ndarray  # (N, 3) simulator truth (NaN for real flights)
    sensor_ids: tuple[int, ...] = ()
    subcarriers: tuple[int, ...] = ()
    run_dirs: list[str] = field(default_factory=list)
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.y)

    def subset(self, idx: np.ndarray) -> Dataset:
        arrays = {f.name: getattr(self, f.name)[idx] for f in fields(self)
                  if isinstance(getattr(self, f.name), np.ndarray)}
        return Dataset(**arrays, sensor_ids=self.sensor_ids, subcarriers=self.subcarriers,
                       run_dirs=self.run_dirs, info=self.info)

    def with_sensors(self, keep: tuple[int, ...]) -> Dataset:
        """The same samples with only the sensors in `keep` present (others masked out)."""
        d = self.subset(np.arange(len(self)))
        drop = np.array([s not in keep for s in self.sensor_ids])
        d.mask = d.mask & ~drop[None, :]
        d.X = np.where(d.mask[:, :, None], d.X, 0.0).astype(np.float32)
        present = d.mask.any(axis=1)
        return d.subset(np.flatnonzero(present))


def _nearest_unique(anchor_t: np.ndarray, t: np.ndarray, tol: float) -> np.ndarray:
    """For each anchor time, the index into sorted `t` of the nearest frame within tol, else -1; one use each."""
    if len(t) == 0:
        return np.full(len(anchor_t), -1)
    hi = np.clip(np.searchsorted(t, anchor_t), 0, len(t) - 1)
    lo = np.clip(hi - 1, 0, len(t) - 1)
    pick = np.where(np.abs(t[lo] - anchor_t) <= np.abs(t[hi] - anchor_t), lo, hi)
    dist = np.abs(t[pick] - anchor_t)
    pick = np.where(dist <= tol, pick, -1)
    # A frame claimed by several anchors goes to the closest one.
    order = np.lexsort((dist, pick))
    first = np.ones(len(order), dtype=bool)
    first[1:] = pick[order][1:] != pick[order][:-1]
    keep = np.zeros(len(pick), dtype=bool)
    keep[order[first]] = True
    return np.where(keep, pick, -1)


def _subcarrier_columns(subcarriers: tuple[int, ...] | None) -> tuple[np.ndarray, tuple[int, ...]]:
    numbers = list(LLTF_SUBCARRIERS)
    if subcarriers is None:
        return np.arange(len(numbers)), tuple(int(s) for s in numbers)
    bad = [s for s in subcarriers if s not in numbers]
    if bad:
        raise ValueError(f"DatasetSettings.subcarriers: {bad} are not valid LLTF subcarriers (-26..-1, +1..+26)")
    return np.array([numbers.index(s) for s in subcarriers]), tuple(subcarriers)


def build_dataset(frames: Frames, settings: DatasetSettings = DatasetSettings()) -> Dataset:  # noqa: B008
    """Align, clean and label; see the module docstring."""
    cols, subcarriers = _subcarrier_columns(settings.subcarriers)
    sensor_ids = settings.sensors or tuple(int(s) for s in np.unique(frames.sensor_id))
    S, f = len(sensor_ids), len(cols)
    rates = [float(m["grid"]["capture"]["rate_hz"]) for m in frames.meta] or [50.0]
    amp_all = np.abs(frames.csi[:, cols]).astype(np.float64)
    out = {k: [] for k in ("X", "mask", "y", "session", "point_id", "run", "t", "target", "truth")}
    dac_modes: set[str] = set()
    n_dropped = n_nopose = 0
    group = frames.run.astype(np.int64) * 10_000_000 + frames.point_id.astype(np.int64)
    order = np.lexsort((frames.host_time, frames.sensor_id, group))
    g_sorted = group[order]
    bounds = np.flatnonzero(np.r_[True, g_sorted[1:] != g_sorted[:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        idx = order[a:b]
        run = int(frames.run[idx[0]])
        tol = 0.5 / rates[run] if run < len(rates) else 0.01
        streams = {}
        for s_i, sid in enumerate(sensor_ids):
            sel = idx[frames.sensor_id[idx] == sid]
            if len(sel) == 0:
                continue
            comp = bool(frames.compensated[sel].any())
            amp, keep, info = preprocess_stream(amp_all[sel], frames.agc_gain[sel], frames.fft_gain[sel],
                                                settings.preprocess, compensated_on_sensor=comp)
            dac_modes.add(info["dac"]["mode"] if info["dac"]["applied"] else "off")
            n_dropped += int((~keep).sum())
            streams[s_i] = (sel[keep], amp[keep])
        if not streams:
            continue
        anchor = max(streams, key=lambda s: len(streams[s][0]))
        a_rows = streams[anchor][0]
        n = len(a_rows)
        X = np.zeros((n, S, f), dtype=np.float32)
        mask = np.zeros((n, S), dtype=bool)
        pose_sum, pose_n = np.zeros((n, 3)), np.zeros(n)
        for s_i, (rows, amp) in streams.items():
            pick = np.arange(n) if s_i == anchor else _nearest_unique(frames.host_time[a_rows],
                                                                      frames.host_time[rows], tol)
            ok = pick >= 0
            X[ok, s_i] = amp[pick[ok]]
            mask[ok, s_i] = True
            r = rows[pick[ok]]
            valid = frames.pose_valid[r]
            pose_sum[np.flatnonzero(ok)[valid]] += frames.pose[r[valid]]
            pose_n[np.flatnonzero(ok)[valid]] += 1
        labelled = pose_n > 0
        n_nopose += int((~labelled).sum())
        y = pose_sum[labelled] / pose_n[labelled, None]
        out["X"].append(X[labelled])
        out["mask"].append(mask[labelled])
        out["y"].append(y.astype(np.float32))
        for k, src in (("session", frames.session), ("point_id", frames.point_id), ("run", frames.run),
                       ("t", frames.host_time), ("target", frames.target), ("truth", frames.truth)):
            out[k].append(src[a_rows[labelled]])
    if not out["X"]:
        empty = Dataset(np.zeros((0, S, f), np.float32), np.zeros((0, S), bool), np.zeros((0, 3), np.float32),
                        *(np.zeros(0, int) for _ in range(3)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)),
                        sensor_ids, subcarriers, [str(p) for p in frames.run_dirs])
        empty.info = {"samples": 0}
        return empty
    cat = {k: np.concatenate(v) for k, v in out.items()}
    ds = Dataset(**cat, sensor_ids=sensor_ids, subcarriers=subcarriers, run_dirs=[str(p) for p in frames.run_dirs])
    ds.info = {
        "samples": len(ds), "frames": len(frames), "frames_dropped_as_outliers": n_dropped,
        "samples_without_valid_pose": n_nopose, "dac_applied": sorted(dac_modes),
        "dac_note": "no gains in the data: DAC off" if dac_modes == {"off"} and settings.preprocess.dac != "off"
        else "", "missing_sensor_share": float(1.0 - ds.mask.mean()),
        "settings": json.loads(settings.key()),
        "rate_hz": float(np.median(rates)),  # the capture rate (frames per second per sensor)
    }
    return ds


def _cache_path(run_dirs: list[Path], settings: DatasetSettings) -> Path:
    h = hashlib.sha256(settings.key().encode())
    for d in run_dirs:
        for p in sorted((d / "captures").glob("*.parquet")) + [d / "meta.json"]:
            st = p.stat()
            h.update(f"{p.resolve()}:{st.st_size}:{st.st_mtime_ns}".encode())
    return run_dirs[0] / "cache" / f"dataset-{h.hexdigest()[:16]}.npz"


def load_dataset(run_dirs: list[str | Path], settings: DatasetSettings = DatasetSettings(),  # noqa: B008
                 cache: bool = True) -> Dataset:
    """Build (or load from cache) the dataset of one or many runs."""
    dirs = [Path(d) for d in run_dirs]
    path = _cache_path(dirs, settings) if cache and dirs else None
    if path is not None and path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in z.files if k != "meta"}
            return Dataset(**arrays, sensor_ids=tuple(meta["sensor_ids"]), subcarriers=tuple(meta["subcarriers"]),
                           run_dirs=meta["run_dirs"], info=meta["info"])
        except (OSError, ValueError, KeyError):
            path.unlink(missing_ok=True)  # a damaged cache is rebuilt, never trusted
    ds = build_dataset(read_runs(dirs), settings)
    if path is not None:
        path.parent.mkdir(exist_ok=True)
        arrays = {f.name: getattr(ds, f.name) for f in fields(ds) if isinstance(getattr(ds, f.name), np.ndarray)}
        meta = {"sensor_ids": ds.sensor_ids, "subcarriers": ds.subcarriers, "run_dirs": ds.run_dirs, "info": ds.info}
        atomic_write(path, lambda handle: np.savez(handle, meta=json.dumps(meta), **arrays))
    return ds
