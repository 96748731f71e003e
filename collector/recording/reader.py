"""Reading run folders: the done captures of one or many runs as flat numpy arrays (`Frames`)."""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from collector.csi.frame import N_LLTF
from collector.csi.layout import decode_lltf
from collector.grid import Grid
from collector.recording.capture import CAPTURE_SCHEMA, load_verified
from collector.recording.meta import CAPTURES, ORDER_POS_FIRST, RecordingError, capture_path, read_meta

log = logging.getLogger(__name__)


@dataclass
class Frames:
    """All frames of one or more runs as flat numpy arrays, one row per CSI frame."""

    run: np.ndarray  # int, index into `meta` / `run_dirs`
    session: np.ndarray
    point_id: np.ndarray
    grid_index: np.ndarray  # (N, 3) int: ix, iy, iz
    target: np.ndarray  # (N, 3) metres, room frame
    sensor_id: np.ndarray
    seq: np.ndarray
    host_time: np.ndarray  # seconds, host clock
    timestamp: np.ndarray  # sensor microseconds
    rssi: np.ndarray
    noise_floor: np.ndarray
    agc_gain: np.ndarray  # float, dB, NaN where not logged
    fft_gain: np.ndarray  # float, quarter-dB steps as logged, NaN where not logged
    channel: np.ndarray
    first_word_invalid: np.ndarray
    compensated: np.ndarray  # bool: the sensor already applied its gain compensation
    csi: np.ndarray  # (N, 52) complex64, subcarriers -26..-1, +1..+26, NaN where invalid
    pose: np.ndarray  # (N, 3) measured by the drone's camera/ToF, NaN where missing
    pose_yaw: np.ndarray
    pose_valid: np.ndarray
    in_tolerance: np.ndarray
    truth: np.ndarray  # (N, 3) simulator truth, NaN for real flights
    attempt: np.ndarray
    meta: list[dict] = field(default_factory=list)
    run_dirs: list[Path] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.point_id)

    def select(self, mask: np.ndarray) -> Frames:
        """The rows where `mask` is true (or at the given indices), same per-run meta."""
        arrays = {f.name: getattr(self, f.name)[mask] for f in fields(self) if f.name not in ("meta", "run_dirs")}
        return Frames(**arrays, meta=self.meta, run_dirs=self.run_dirs)


@dataclass
class Run:
    path: Path
    meta: dict
    grid: Grid
    frames: Frames
    problems: list[str] = field(default_factory=list)  # captures listed as done but left out, and why


def _to_frames(table: pa.Table, reversed_order: bool, run: int, source: Path) -> Frames:
    def num(name: str, dtype: Any = None, fill: Any = None) -> np.ndarray:
        col = table.column(name)
        if fill is not None:
            col = pc.fill_null(col, fill)
        elif dtype is float:
            col = col.cast(pa.float64())
        a = col.to_numpy()
        return a if dtype in (None, float) else a.astype(dtype)

    secondary, fwi, parts, start = num("secondary_channel"), num("first_word_invalid", bool, False), [], 0
    for chunk in table.column("raw").chunks:  # per chunk: binary offsets are int32, a whole dataset may not fit
        _, off_buf, data_buf = chunk.buffers()
        offsets = np.frombuffer(off_buf, np.int32)[chunk.offset:chunk.offset + len(chunk) + 1]
        data = np.frombuffer(data_buf, np.int8) if data_buf is not None else np.empty(0, np.int8)
        try:
            parts.append(decode_lltf(data, offsets, secondary[start:start + len(chunk)], fwi[start:start + len(chunk)],
                                     reversed_order))
        except ValueError as e:
            raise RecordingError(source, "raw", str(e)) from None
        start += len(chunk)
    csi = np.concatenate(parts) if parts else np.empty((0, N_LLTF), np.complex64)
    xyz = lambda prefix: np.stack([num(f"{prefix}{a}", float) for a in "xyz"], axis=1).reshape(-1, 3)  # noqa: E731
    return Frames(
        run=np.full(table.num_rows, run, dtype=np.int32), session=num("session"), point_id=num("point_id"),
        grid_index=np.stack([num(k, np.int32) for k in ("ix", "iy", "iz")], axis=1).reshape(-1, 3),
        target=xyz("target_"), sensor_id=num("sensor_id"), seq=num("seq"), host_time=num("host_time"),
        timestamp=num("timestamp"), rssi=num("rssi"), noise_floor=num("noise_floor"),
        agc_gain=num("agc_gain", float), fft_gain=num("fft_gain", float), channel=num("channel"),
        first_word_invalid=fwi, compensated=num("compensated", bool, False),
        csi=csi, pose=xyz("pose_"), pose_yaw=num("pose_yaw", float), pose_valid=num("pose_valid", bool, False),
        in_tolerance=num("in_tolerance", bool, False), truth=xyz("true_"), attempt=num("attempt"),
    )


def read_run(run_dir: Path, run_index: int = 0, *, strict: bool = False) -> Run:
    """Load the done captures of one run (files present but not listed as done are ignored).

    Each capture is checked against what meta.json recorded when it was written (sha256, frame count) and
    read in full. A bad one is left out, logged and listed in `Run.problems`, and the rest is read;
    `strict=True` raises RecordingError on the first bad capture instead."""
    run_dir = Path(run_dir)
    meta, grid = read_meta(run_dir)
    targets = {t.point_id: t for t in grid.targets()}
    records = meta["progress"].get("captures", {})
    tables, problems = [], []
    for pid in sorted(meta["progress"]["done"]):
        path = capture_path(run_dir, pid)
        try:
            tables.append(load_verified(path, targets[pid], records.get(str(pid))))
            continue
        except RecordingError as e:
            if strict:
                raise
            problems.append(f"{e}; point {pid} left out")
        log.warning("%s", problems[-1])
    table = pa.concat_tables(tables) if tables else CAPTURE_SCHEMA.empty_table()
    frames = _to_frames(table, meta["csi"]["subcarrier_order"] == ORDER_POS_FIRST, run_index, run_dir / CAPTURES)
    frames.meta, frames.run_dirs = [meta], [run_dir]
    return Run(run_dir, meta, grid, frames, problems)


def read_runs(dirs: Iterable[Path], *, strict: bool = False) -> Frames:
    """Load many runs into one Frames; `frames.run` indexes `frames.meta` and `frames.run_dirs`."""
    runs = [read_run(d, i, strict=strict) for i, d in enumerate(dirs)]
    if not runs:
        return _to_frames(CAPTURE_SCHEMA.empty_table(), False, 0, Path("."))
    arrays = {f.name: np.concatenate([getattr(r.frames, f.name) for r in runs])
              for f in fields(Frames) if f.name not in ("meta", "run_dirs")}
    return Frames(**arrays, meta=[r.meta for r in runs], run_dirs=[r.path for r in runs])
