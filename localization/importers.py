"""Importers: outside data -> CiUAV recordings, so the same train / evaluate commands run on it.

- `import_npy`: the authors' published format (REFERENCE.md section 9): `*_data.npy` (N, 3, 51) float64
  amplitudes of int8 IQ and `*_label.npy` (N, 3, 3). A recording stores raw int8 IQ, so each amplitude a is
  turned back into an int8 pair (I, Q) with I^2 + Q^2 = round(a^2) (nearest representable magnitude when no
  pair has exactly that sum); the amplitude round-trips, the phase is lost (set to the smallest angle of
  such a pair in the first quadrant: I >= Q >= 0, 128 only as -128). The 51 values are taken as LLTF
  subcarriers -26..-1, +1..+25 (the authors drop one edge subcarrier; which one is not documented, we
  assume +26); +26 is stored as 0 and meta says `valid_subcarriers: 51`. No gains (agc/fft null): DAC is
  off for such runs.
- `import_esp_csi`: raw esp-csi / ESP32-CSI-Tool logs (any of the four line formats), one file = one
  sensor at one position. Repeated imports into one run add to it. Sensors share no clock in such logs,
  so frames are paired by index: host_time = index / rate of the point.

Both synthesize the run's Grid from the positions: a regular x/y lattice whose step is the greatest common
divisor of the position differences (positions quantised to 0.1 mm), the unique heights, a geofence 0.25 m
around the data (clipped at the room's origin corner), a room 0.5 m beyond it, sensors at ceiling corners
(their true positions are unknown: `positions_known: false`) and one placeholder ArUco marker. RunWriter
cannot replace a run's grid, so when an esp-csi import needs a larger grid the run is rebuilt under the new
grid in a sibling folder and swapped in (`_swap_in`); every point is rewritten with its new point id.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Sequence
from dataclasses import asdict, replace
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from collector.csi.frame import N_LLTF, CsiFrame
from collector.csi.layout import decode_lltf, raw_kind
from collector.csi.parse import CsiBatch, parse_lines
from collector.grid import Grid, GridError, Target, parse_grid
from collector.recording import (
    META_NAME,
    RecordingError,
    RunWriter,
    capture_path,
    read_run,
)

log = logging.getLogger(__name__)

QUANTUM = 1e-4  # metres: positions closer than this are the same point
MAX_TARGETS = 100_000
NPY_FMT, NPY_VALUES = "authors-npy", 51
DEFAULT_RATE_HZ = 50.0
PHASE_NOTE = ("phase lost: amplitudes only; (I, Q) chosen with I >= Q >= 0 (-128 for 128) and "
              "I^2 + Q^2 = round(amplitude^2)")
SUBCARRIER_NOTE = "51 values -> LLTF -26..-1, +1..+25 (assumed); +26 stored as 0"


class ImporterError(ValueError):
    """Input that cannot be imported: the message names the file, what is wrong and the value."""


# ---------------------------------------------------------------------------------------------- amplitude -> IQ

@cache
def _magnitude_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every int8 magnitude sqrt(I^2 + Q^2), sorted, with the (I, Q) pair of smallest phase giving it."""
    i, q = np.meshgrid(np.arange(129), np.arange(129), indexing="ij")  # |I|, |Q| up to 128 (int8 -128)
    keep = q <= i
    i, q = i[keep], q[keep]
    n = i * i + q * q
    order = np.lexsort((-i, n))  # per sum, the largest I (smallest angle) first
    n, i, q = n[order], i[order], q[order]
    first = np.r_[True, n[1:] != n[:-1]]
    signed = lambda v: np.where(v == 128, -128, v).astype(np.int8)  # noqa: E731  (128 only as -128)
    return np.sqrt(n[first].astype(np.float64)), signed(i[first]), signed(q[first])


def iq_from_amplitude(amplitude: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(I, Q) int8 arrays whose magnitude is the representable one nearest to `amplitude`, and the max error."""
    a = np.asarray(amplitude, dtype=np.float64)
    mags, re, im = _magnitude_table()
    hi = np.clip(np.searchsorted(mags, a), 1, len(mags) - 1)
    pick = np.where(np.abs(mags[hi - 1] - a) <= np.abs(mags[hi] - a), hi - 1, hi)
    err = float(np.abs(mags[pick] - a).max()) if a.size else 0.0
    return re[pick], im[pick], err


def lltf_raw(real: np.ndarray, imag: np.ndarray) -> np.ndarray:
    """(N, 52) int8 real / imag in frequency order -> (N, 104) raw bytes, pairs imaginary first."""
    raw = np.empty((real.shape[0], 2 * N_LLTF), np.int8)
    raw[:, 0::2], raw[:, 1::2] = imag, real
    return raw


# ---------------------------------------------------------------------------------------------- grid synthesis

def _axis(q: np.ndarray, axis: str, source: str) -> tuple[float, float, int]:
    """(origin, size, points) of the regular lattice through the quantised values `q`."""
    u = np.unique(q)
    if len(u) == 1:
        return float(u[0] * QUANTUM), 0.0, 1
    step = int(np.gcd.reduce(np.diff(u)))
    n = int((u[-1] - u[0]) // step) + 1
    if n > 1000:
        raise ImporterError(f"{source}: {axis} positions need a lattice of {n} points (step {step * QUANTUM:g} m, "
                            "at most 1000): round the positions to a coarser step")
    return float(u[0] * QUANTUM), float((u[-1] - u[0]) * QUANTUM), n


def synthesize_grid(positions: np.ndarray, name: str, sensor_ids: Sequence[int], rate_hz: float, frames: int,
                    source: str, channel: int = 6) -> Grid:
    """A Grid whose targets include every position (P, 3); see the module docstring for the choices."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(p).all():
        raise ImporterError(f"{source}: positions must be finite numbers (got {p[~np.isfinite(p).all(1)][0]})")
    if (p[:, :2] < 0).any() or (p[:, 2] <= 0).any():
        bad = p[(p[:, :2] < 0).any(1) | (p[:, 2] <= 0)][0].tolist()
        raise ImporterError(f"{source}: position {bad} outside the room frame (origin at a floor corner: x, y >= 0, "
                            "z > 0): shift the positions")
    q = np.round(p / QUANTUM).astype(np.int64)
    (x0, sx, nx), (y0, sy, ny) = _axis(q[:, 0], "x", source), _axis(q[:, 1], "y", source)
    heights = [float(h * QUANTUM) for h in np.unique(q[:, 2])]
    if nx * ny * len(heights) > MAX_TARGETS:
        raise ImporterError(f"{source}: the positions need {nx * ny * len(heights)} grid targets (at most "
                            f"{MAX_TARGETS}): round them to a coarser step")
    lo, hi = np.maximum(p.min(0) - 0.25, 0.0), p.max(0) + 0.25
    margin = float(np.min(p.min(0) - lo))
    room = (round(float(hi[0]) + 0.5, 4), round(float(hi[1]) + 0.5, 4))
    ceiling = max(2.5, round(float(hi[2]) + 0.3, 4))
    corners = [(0.0, 0.0), (room[0], 0.0), (0.0, room[1]), (room[0], room[1])]
    sensors = [{"id": int(s), "position": [*corners[i % 4], ceiling]} for i, s in enumerate(sorted(set(sensor_ids)))]
    data = {
        "schema": 1, "name": name,
        "area": {"origin": [x0, y0], "size": [sx, sy], "points": [nx, ny]}, "heights": heights,
        "capture": {"frames": max(1, int(frames)), "rate_hz": float(rate_hz)},
        "aruco": {"dictionary": "DICT_4X4_50", "marker_size": 0.2, "markers": [{"id": 0, "x": x0, "y": y0}]},
        "geofence": {"min": lo.round(6).tolist(), "max": hi.round(6).tolist(), "margin": round(margin, 6)},
        "room": {"size": list(room), "ceiling": ceiling, "sensors": sensors},
        "radio": {"channel": channel if 1 <= channel <= 13 else 6},
    }
    try:
        return parse_grid(data, f"{source}: synthesized grid")
    except GridError as e:
        raise ImporterError(str(e)) from None


def _key(xyz: Sequence[float]) -> tuple[int, int, int]:
    return tuple(int(v) for v in np.round(np.asarray(xyz, dtype=np.float64) / QUANTUM))


def targets_by_position(grid: Grid) -> dict[tuple[int, int, int], Target]:
    return {_key(t.xyz): t for t in grid.targets()}


def _sensors_meta(grid: Grid) -> list[dict]:
    return [{"id": s.id, "position": list(s.position), "simulated": False, "positions_known": False}
            for s in grid.room.sensors]


# ---------------------------------------------------------------------------------------------- authors' npy

def _load(path: Path, shape_tail: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.load(Path(path), allow_pickle=False)
    except FileNotFoundError:
        raise ImporterError(f"{path}: file not found") from None
    except (OSError, ValueError) as e:
        raise ImporterError(f"{path}: not a readable .npy file: {e}") from None
    if not isinstance(a, np.ndarray) or a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        raise ImporterError(f"{path}: shape must be (N, {', '.join(map(str, shape_tail))}) (got {a.shape})")
    if a.dtype.kind not in "iuf":
        raise ImporterError(f"{path}: must hold numbers (got dtype {a.dtype})")
    bad = ~np.isfinite(a)
    if bad.any():
        raise ImporterError(f"{path}: {int(bad.sum())} NaN/inf values (first at index "
                            f"{tuple(int(i) for i in np.argwhere(bad)[0])})")
    return a.astype(np.float64)


def import_npy(data: Path, labels: Path, out: Path, session: int = 0, rate_hz: float = DEFAULT_RATE_HZ) -> Path:
    """Authors' (N, 3, 51) amplitudes + (N, 3, 3) labels -> a new run folder `out`; returns it."""
    amp, lab = _load(data, (3, NPY_VALUES)), _load(labels, (3, 3))
    if len(amp) != len(lab):
        raise ImporterError(f"{data} has {len(amp)} samples but {labels} has {len(lab)}")
    if not len(amp):
        raise ImporterError(f"{data}: no samples")
    if amp.min() < 0 or amp.max() > _magnitude_table()[0][-1]:
        raise ImporterError(f"{data}: amplitudes must lie in 0..{_magnitude_table()[0][-1]:.1f} "
                            f"(got {amp.min():g}..{amp.max():g})")
    if not rate_hz > 0:
        raise ImporterError(f"rate_hz must be > 0 (got {rate_hz})")
    spread = np.abs(lab - lab[:, :1]).max(axis=(1, 2))
    if (spread > QUANTUM).any():
        k = int(np.argmax(spread))
        raise ImporterError(f"{labels}: sample {k} has different positions per sensor ({lab[k].tolist()})")
    pos = lab[:, 0]
    keys, point_of = np.unique(np.round(pos / QUANTUM).astype(np.int64), axis=0, return_inverse=True)
    point_of = point_of.ravel()
    n, s_count = len(amp), amp.shape[1]
    grid = synthesize_grid(keys * QUANTUM, f"imported-{Path(data).stem}", range(1, s_count + 1), rate_hz,
                           int(np.bincount(point_of).max()), str(labels))
    by_pos = targets_by_position(grid)

    full = np.zeros((n, s_count, N_LLTF))
    full[:, :, :NPY_VALUES] = amp  # +26 (index 51) stays 0
    re, im, err = iq_from_amplitude(full)
    raw = lltf_raw(re.reshape(-1, N_LLTF), im.reshape(-1, N_LLTF)).reshape(n, s_count, -1)
    csi = (re.astype(np.float32) + 1j * im.astype(np.float32)).astype(np.complex64)
    info = {"kind": NPY_FMT, "data": str(data), "labels": str(labels), "samples": n, "valid_subcarriers": NPY_VALUES,
            "subcarrier_map": SUBCARRIER_NOTE, "phase": PHASE_NOTE, "max_amplitude_error": err,
            "sensor_positions_known": False, "rate_hz": rate_hz}
    out = Path(out)
    writer = RunWriter.create(out.parent, grid, session=session, seed=None, drone="none (imported)",
                              sensors_meta=_sensors_meta(grid), name=out.name,
                              notes=f"imported from {Path(data).name}; valid_subcarriers: {NPY_VALUES}; "
                                    f"{SUBCARRIER_NOTE}; {PHASE_NOTE}; no gains (DAC off)")
    writer.update(importer=info)
    for p, key in enumerate(keys):
        samples = np.flatnonzero(point_of == p)
        frames = [CsiFrame(sensor_id=s + 1, seq=int(k), host_time=k / rate_hz, timestamp=round(k / rate_hz * 1e6),
                           rssi=0, noise_floor=0, agc_gain=None, fft_gain=None, channel=0, secondary_channel=0, cwb=0,
                           first_word_invalid=False, csi=csi[k, s], raw=raw[k, s], fmt=NPY_FMT)
                  for k in samples for s in range(s_count)]
        xyz = lab[samples].reshape(-1, 3)  # same order as frames: sample-major, sensor-minor
        writer.write_capture(by_pos[_key(key * QUANTUM)], frames, _labels(xyz))
    writer.set_status("complete", importer=NPY_FMT)
    log.info("imported %d samples at %d points from %s into %s (max amplitude error %.3g)",
             n, len(keys), data, out, err)
    return out


def _labels(xyz: np.ndarray) -> dict[str, Any]:
    n = len(xyz)
    return {"pose_x": xyz[:, 0], "pose_y": xyz[:, 1], "pose_z": xyz[:, 2], "pose_valid": np.ones(n, bool),
            "in_tolerance": np.ones(n, bool)}


# ---------------------------------------------------------------------------------------------- esp-csi logs

def rate_from_timestamps(timestamps: np.ndarray) -> float | None:
    """Mean frame rate (Hz) if the timestamps look like a non-decreasing microsecond clock, else None."""
    t = np.asarray(timestamps, dtype=np.float64)
    if len(t) < 2 or (np.diff(t) < 0).any() or t[-1] <= t[0]:
        return None
    rate = (len(t) - 1) * 1e6 / (t[-1] - t[0])
    return float(rate) if 1.0 <= rate <= 1000.0 else None


def _recordable(batch: CsiBatch) -> tuple[list[np.ndarray], int]:
    """Per frame the raw bytes to store: as printed where the recording decodes them to the parser's CSI, else
    the 52 LLTF pairs rebuilt from the parsed CSI (C5/C6 buffers, older esp-radar order). Also the count rebuilt."""
    lengths = np.asarray(batch.raw_len, dtype=np.int64)
    kind = raw_kind(lengths, batch.secondary_channel)
    ok = kind >= 0
    rows = np.flatnonzero(ok)
    if len(rows):
        offsets = np.r_[0, np.cumsum(lengths[rows])]
        values = np.concatenate([batch.raw[i, :lengths[i]] for i in rows])
        decoded = decode_lltf(values, offsets, batch.secondary_channel[rows], batch.first_word_invalid[rows])
        want = batch.csi[rows]
        same = ((decoded == want) | (np.isnan(decoded) & np.isnan(want))).all(axis=1)
        ok[rows[~same]] = False
    csi = np.nan_to_num(batch.csi.astype(np.complex128), nan=0.0)
    rebuilt = lltf_raw(csi.real.astype(np.int8), csi.imag.astype(np.int8))
    raws = [batch.raw[i, :lengths[i]] if ok[i] else rebuilt[i] for i in range(len(batch))]
    return raws, int((~ok).sum())


def _read_point(run_dir: Path, pid: int) -> tuple[list[CsiFrame], np.ndarray]:
    """Frames of one stored capture (raw as stored) and their pose labels (n, 3)."""
    t = pq.read_table(capture_path(run_dir, pid)).to_pydict()
    frames = []
    for i in range(len(t["seq"])):
        frames.append(CsiFrame(
            sensor_id=t["sensor_id"][i], seq=t["seq"][i], host_time=t["host_time"][i], timestamp=t["timestamp"][i],
            rssi=t["rssi"][i], noise_floor=t["noise_floor"][i], agc_gain=t["agc_gain"][i], fft_gain=t["fft_gain"][i],
            channel=t["channel"][i], secondary_channel=t["secondary_channel"][i], cwb=t["cwb"][i],
            first_word_invalid=t["first_word_invalid"][i], csi=np.zeros(N_LLTF, np.complex64),
            raw=np.frombuffer(t["raw"][i], np.int8), fmt=t["fmt"][i], compensated=t["compensated"][i],
            mac=t["mac"][i], rate=t["rate"][i], sig_mode=t["sig_mode"][i], mcs=t["mcs"][i]))
    pose = np.array([t["pose_x"], t["pose_y"], t["pose_z"]], dtype=np.float64).T.reshape(-1, 3)
    return frames, pose


def _swap_in(new_dir: Path, out: Path) -> None:
    """Replace folder `out` by the complete folder `new_dir` (same parent). A crash between the two renames
    leaves `out` missing and `<out>.old` beside it; `_recover` puts things right on the next import."""
    old = out.with_name(out.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    out.rename(old)
    new_dir.rename(out)
    shutil.rmtree(old, ignore_errors=True)
    shutil.rmtree(new_dir.parent, ignore_errors=True)


def _recover(out: Path) -> None:
    staging, old = _staging_root(out), out.with_name(out.name + ".old")
    if not out.exists() and (staging / out.name / META_NAME).exists():
        (staging / out.name).rename(out)  # crashed between the renames: the staged run is complete
    shutil.rmtree(staging, ignore_errors=True)
    if out.exists():
        shutil.rmtree(old, ignore_errors=True)


def _staging_root(out: Path) -> Path:
    return out.with_name(out.name + ".rebuild")


def _rebuild(writer: RunWriter, grid: Grid, out: Path) -> RunWriter:
    """The run under a new grid: every captured point rewritten with its new point id, then swapped in."""
    meta, staging = writer.meta, _staging_root(out)
    shutil.rmtree(staging, ignore_errors=True)
    new = RunWriter.create(staging, grid, session=meta["session"], seed=meta["seed"], drone=meta["drone"],
                           sensors_meta=_sensors_meta(grid), name=out.name, notes=meta["notes"])
    new.update(importer=meta.get("importer", {}))
    by_pos = targets_by_position(grid)
    old_targets = {t.point_id: t for t in writer.grid.targets()}
    for pid in sorted(writer.done_points()):
        frames, pose = _read_point(out, pid)
        missing = meta["progress"]["missing_sensors"].get(str(pid), [])
        new.write_capture(by_pos[_key(old_targets[pid].xyz)], frames, _labels(pose), missing_sensors=missing)
    _swap_in(new.run_dir, out)
    return RunWriter.open(out)


def _open_or_create(out: Path, position: np.ndarray, sensors: set[int], session: int, rate: float, frames: int,
                    channel: int, source: str) -> RunWriter:
    _recover(out)
    if not (out / META_NAME).exists():
        grid = synthesize_grid(position[None], "imported-esp-csi", sorted({1, 2, 3} | sensors), rate, frames, source,
                               channel)
        writer = RunWriter.create(out.parent, grid, session=session, seed=None, drone="none (imported)",
                                  sensors_meta=_sensors_meta(grid), name=out.name,
                                  notes="imported from esp-csi / ESP32-CSI-Tool logs; sensors paired by frame index")
        writer.update(importer={"kind": "esp-csi", "sensor_positions_known": False, "points": {}, "imports": []})
        return writer
    writer = RunWriter.open(out)
    if writer.meta["session"] != session:
        raise ImporterError(f"{out}: the run is session {writer.meta['session']}, not {session}")
    grid = writer.grid
    known = {s.id for s in grid.room.sensors}
    if _key(position) in targets_by_position(grid) and sensors <= known:
        return writer
    done = [t for t in grid.targets() if t.point_id in writer.done_points()]
    positions = np.array([t.xyz for t in done] + [tuple(position)])
    new_grid = synthesize_grid(positions, grid.name, sorted(known | sensors), grid.capture.rate_hz,
                               grid.capture.frames, source, grid.channel)
    log.info("%s: grid extended for position %s; run rebuilt", out, position.tolist())
    return _rebuild(writer, new_grid, out)


def import_esp_csi(files: list[Path], position: tuple[float, float, float], out: Path, sensor: int | None = None,
                   session: int = 0, rate_hz: float | None = None) -> Path:
    """Raw CSI logs (one sensor each, at `position`) -> frames of that point in run `out` (created or extended).

    Sensor id per file: `sensor`, else 1, 2, 3... in file order. host_time = index / rate, where the rate is
    the point's (fixed by its first import: `rate_hz`, else from the file's microsecond timestamps, else 50 Hz)
    and index continues after the sensor's frames already at the point. Per-file ParseStats are logged and
    kept in meta `importer.imports`.
    """
    out, pos = Path(out), np.asarray(position, dtype=np.float64).reshape(3)
    if not files:
        raise ImporterError("import_esp_csi: no files given")
    parsed = []
    for i, path in enumerate(map(Path, files)):
        sid = int(sensor) if sensor is not None else i + 1
        try:
            batch, stats = parse_lines(path.read_bytes(), sensor_id=sid)
        except FileNotFoundError:
            raise ImporterError(f"{path}: file not found") from None
        if not len(batch):
            raise ImporterError(f"{path}: no CSI lines ({asdict(stats)})")
        parsed.append((path, sid, batch, stats))
    file_rate = rate_hz or rate_from_timestamps(parsed[0][2].timestamp)
    channels = np.concatenate([b.channel for _, _, b, _ in parsed])
    writer = _open_or_create(out, pos, {sid for _, sid, _, _ in parsed}, session, file_rate or DEFAULT_RATE_HZ,
                             max(len(b) for _, _, b, _ in parsed), int(np.bincount(channels).argmax()), str(files[0]))
    target = targets_by_position(writer.grid)[_key(pos)]
    importer = writer.meta.get("importer", {})
    point_key = ",".join(f"{v:.4f}" for v in np.asarray(_key(pos)) * QUANTUM)
    point = importer.setdefault("points", {}).setdefault(point_key, {"rate_hz": file_rate or DEFAULT_RATE_HZ})
    rate = float(point["rate_hz"])
    frames, pose = ([], np.zeros((0, 3)))
    if target.point_id in writer.done_points():
        frames, pose = _read_point(out, target.point_id)
    for path, sid, batch, stats in parsed:
        raws, rebuilt = _recordable(batch)
        start = sum(f.sensor_id == sid for f in frames)
        new = [replace(batch[i], host_time=(start + i) / rate, raw=raws[i]) for i in range(len(batch))]
        frames += new
        pose = np.vstack([pose, np.tile(pos, (len(new), 1))])
        own = rate_from_timestamps(batch.timestamp)
        report = {"file": str(path), "sensor": sid, "position": pos.tolist(), "point_id": target.point_id,
                  "frames": len(new), "raw_rebuilt": rebuilt, "file_rate_hz": own, "rate_hz_used": rate,
                  "stats": asdict(stats) | {"skipped": stats.skipped}}
        importer.setdefault("imports", []).append(report)
        log.info("imported %s: %s", path, report)
    present = {f.sensor_id for f in frames}
    writer.write_capture(target, frames, _labels(pose),
                         missing_sensors=sorted({s.id for s in writer.grid.room.sensors} - present))
    writer.update(importer=importer)
    writer.set_status("complete", importer="esp-csi")
    return out


def imported_summary(run_dir: Path) -> dict[str, Any]:
    """Frames per (point, sensor) of a run, for checks and the CLI: {point_id: {sensor_id: count}}."""
    f = read_run(run_dir).frames
    out: dict[int, dict[int, int]] = {}
    for p, s in zip(f.point_id.tolist(), f.sensor_id.tolist(), strict=True):
        out.setdefault(p, {}).setdefault(s, 0)
        out[p][s] += 1
    return out


__all__ = ["ImporterError", "RecordingError", "import_esp_csi", "import_npy", "imported_summary", "iq_from_amplitude",
           "rate_from_timestamps", "synthesize_grid"]
