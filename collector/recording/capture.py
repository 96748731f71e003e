"""One capture file (one point-height): its parquet columns, CsiFrames + labels -> table, and the checks
a stored table must pass before it is read.

The columns are documented in docs/recording-format.md.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from collector.csi.frame import CsiFrame
from collector.csi.layout import raw_kind
from collector.grid import Target
from collector.recording.meta import ORDER_POS_FIRST, RECORDING_SCHEMA, RecordingError

PARQUET_KEY = b"ciuav.recording_schema"
LABEL_FIELDS = ("pose_x", "pose_y", "pose_z", "pose_yaw", "pose_valid", "in_tolerance", "true_x", "true_y", "true_z")

# Parquet column name -> arrow type, in file order. Nullable: agc/fft gains, pose_*, true_*.
CAPTURE_COLUMNS: dict[str, pa.DataType] = {
    "session": pa.int32(), "point_id": pa.int32(), "ix": pa.int16(), "iy": pa.int16(), "iz": pa.int16(),
    "target_x": pa.float64(), "target_y": pa.float64(), "target_z": pa.float64(),
    "sensor_id": pa.int16(), "seq": pa.int64(), "host_time": pa.float64(), "timestamp": pa.int64(),
    "rssi": pa.int16(), "noise_floor": pa.int16(), "agc_gain": pa.int16(), "fft_gain": pa.int16(),
    "channel": pa.int16(), "secondary_channel": pa.int8(), "cwb": pa.int8(), "first_word_invalid": pa.bool_(),
    "rate": pa.int16(), "sig_mode": pa.int8(), "mcs": pa.int8(), "mac": pa.string(), "fmt": pa.string(),
    "compensated": pa.bool_(), "raw": pa.binary(),
    "pose_x": pa.float64(), "pose_y": pa.float64(), "pose_z": pa.float64(), "pose_yaw": pa.float64(),
    "pose_valid": pa.bool_(), "in_tolerance": pa.bool_(),
    "true_x": pa.float64(), "true_y": pa.float64(), "true_z": pa.float64(), "attempt": pa.int16(),
}
CAPTURE_SCHEMA = pa.schema(list(CAPTURE_COLUMNS.items()), metadata={PARQUET_KEY: str(RECORDING_SCHEMA).encode()})
# CsiFrame attributes stored as they are, one column each.
_STORED_FRAME_FIELDS = ("sensor_id", "seq", "host_time", "timestamp", "rssi", "noise_floor", "agc_gain", "fft_gain",
                        "channel", "secondary_channel", "cwb", "first_word_invalid", "rate", "sig_mode", "mcs", "mac",
                        "fmt")


def capture_table(path: Path, t: Target, frames: list[CsiFrame], labels: dict, meta: dict, attempt: int) -> pa.Table:
    """The table of one capture; RecordingError (naming `path`, the frame and the field) on a bad value."""
    n = len(frames)
    cols: dict[str, Any] = {k: [getattr(f, k) for f in frames] for k in _STORED_FRAME_FIELDS}
    cols["compensated"] = [bool(f.compensated) for f in frames]
    raws = []
    for i, f in enumerate(frames):
        r = np.asarray(f.raw).ravel()
        if r.dtype != np.int8 and (r.size and (r.min() < -128 or r.max() > 127) or r.dtype.kind not in "iu"):
            raise RecordingError(path, f"frames[{i}].raw", "must hold int8 values", r.dtype)
        raws.append(r.astype(np.int8))
    offsets = np.concatenate([[0], np.cumsum([r.size for r in raws])]).astype(np.int32)
    kinds = raw_kind(np.diff(offsets), np.asarray(cols["secondary_channel"], dtype=np.int64),
                     meta["csi"]["subcarrier_order"] == ORDER_POS_FIRST)
    if (kinds < 0).any():
        i = int(np.argmax(kinds < 0))
        raise RecordingError(path, f"frames[{i}].raw", "length must be 104 (LLTF) or a full buffer >= 128",
                             raws[i].size)
    values = np.concatenate(raws) if raws else np.empty(0, np.int8)
    cols["raw"] = pa.Array.from_buffers(pa.binary(), n, [None, pa.py_buffer(offsets), pa.py_buffer(values)])
    for key in labels:
        if key not in LABEL_FIELDS:
            raise RecordingError(path, f"labels.{key}", f"unknown label (allowed: {', '.join(LABEL_FIELDS)})")
    for key in LABEL_FIELDS:
        v = labels.get(key)
        if v is None:
            cols[key] = pa.nulls(n, CAPTURE_COLUMNS[key])
            continue
        a = np.asarray(v, dtype=bool if CAPTURE_COLUMNS[key] == pa.bool_() else np.float64)
        if a.shape != (n,):
            raise RecordingError(path, f"labels.{key}", f"must hold one value per frame ({n})", a.shape)
        cols[key] = a
    const = {"session": meta["session"], "point_id": t.point_id, "ix": t.ix, "iy": t.iy, "iz": t.iz,
             "target_x": t.x, "target_y": t.y, "target_z": t.z, "attempt": attempt}
    for key, v in const.items():
        cols[key] = np.full(n, v, dtype=CAPTURE_COLUMNS[key].to_pandas_dtype())
    try:
        arrays = [pa.array(cols[k], type=typ) if not isinstance(cols[k], pa.Array) else cols[k]
                  for k, typ in CAPTURE_COLUMNS.items()]
    except (pa.ArrowException, TypeError, ValueError) as e:
        raise RecordingError(path, "frames", f"a field does not fit its column type: {e}") from None
    return pa.Table.from_arrays(arrays, schema=CAPTURE_SCHEMA)


_INT_RANGES = {k: (-(2 ** (t.bit_width - 1)), 2 ** (t.bit_width - 1) - 1)
               for k, t in CAPTURE_COLUMNS.items() if pa.types.is_signed_integer(t)}


def frame_problem(f: CsiFrame) -> str | None:
    """None when every stored header field of `f` fits its column, else "field=value" (shortened).

    A well-formed line can carry a value the chip never produces (rssi 40000, from a spoofed or broken
    datagram); the mission drops and counts such a frame instead of failing the whole capture's write."""
    for k in _STORED_FRAME_FIELDS:
        v = getattr(f, k, None)
        if k in _INT_RANGES:
            if v is None and k in ("agc_gain", "fft_gain"):
                continue
            lo, hi = _INT_RANGES[k]
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
                return f"{k}={str(v)[:40]}"
        elif k == "host_time" and not (isinstance(v, (int, float)) and np.isfinite(v)):
            return f"{k}={str(v)[:40]}"
        elif k in ("mac", "fmt") and not isinstance(v, str):
            return f"{k}={str(v)[:40]}"
    return None


def frame_problems(frames: list[CsiFrame]) -> list[str | None]:
    """`frame_problem` of every frame, one column at a time (a capture's ~1,500 frames in a few list passes,
    not a dozen attribute checks per frame): the per-frame check runs only when a column holds something else
    than plain in-range ints, finite floats and strings."""
    if _columns_fit(frames):
        return [None] * len(frames)
    return [frame_problem(f) for f in frames]


def _columns_fit(frames: list[CsiFrame]) -> bool:
    for k in _STORED_FRAME_FIELDS:
        values = [getattr(f, k, None) for f in frames]
        types = set(map(type, values))
        if k in _INT_RANGES:
            if k in ("agc_gain", "fft_gain") and type(None) in types:
                types.discard(type(None))
                values = [v for v in values if v is not None]
            if not types <= {int}:  # bool, numpy integers, anything else: the per-frame check decides
                return False
            lo, hi = _INT_RANGES[k]
            if values and not (lo <= min(values) and max(values) <= hi):
                return False
        elif k == "host_time":
            if not types <= {int, float} or (values and not np.isfinite(np.asarray(values, dtype=float)).all()):
                return False
        elif k in ("mac", "fmt") and not types <= {str}:
            return False
    return True


def file_sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def verify_capture(path: Path, target: Target, record: dict | None) -> str | None:
    """None when `load_verified` accepts the file, else why not (the error's text without the path)."""
    try:
        load_verified(path, target, record)
    except RecordingError as e:
        return f"{e.field}: {e.problem}" if e.field else e.problem
    return None


def load_verified(path: Path, target: Target, record: dict | None) -> pa.Table:
    """The table of `target`'s capture file, checked whole and its own, or RecordingError: a full read (every
    data page decoded, every row of this point), then against `record` (meta.json's note of it when it was
    written; older runs have none): the content hash, the frame count, and this point's coordinates."""
    if not path.exists():
        raise RecordingError(path, "", "missing")
    problem = capture_file_problem(path)
    if problem:
        raise RecordingError(path, "", problem)
    table = read_capture(path, target.point_id)
    if record and record.get("sha256") and not record.get("replacing"):
        try:
            digest = file_sha256(path)
        except OSError as e:
            raise RecordingError(path, "", f"unreadable: {e}") from None
        if digest != record["sha256"]:
            raise RecordingError(path, "sha256", "content differs from the hash recorded when it was written "
                                                 "(corrupt or replaced)")
    if record and isinstance(record.get("rows"), int) and table.num_rows != record["rows"]:
        raise RecordingError(path, "rows", f"holds {table.num_rows} frames, {record['rows']} were written")
    for name, want in (("target_x", target.x), ("target_y", target.y), ("target_z", target.z)):
        if table.num_rows and pc.any(pc.not_equal(table.column(name), want)).as_py():
            raise RecordingError(path, name, f"is not point {target.point_id}'s ({want})")
    return table


def capture_file_problem(path: Path) -> str | None:
    """None when the file is a complete capture of this schema (from its footer alone), else why not."""
    try:
        md = pq.read_metadata(path)
    except (OSError, pa.ArrowException) as e:
        return f"unreadable parquet ({e})"
    version = (md.metadata or {}).get(PARQUET_KEY)
    if version != str(RECORDING_SCHEMA).encode():
        return f"wrong or missing {PARQUET_KEY.decode()} in parquet metadata (got {version!r})"
    return None


def _column(table: pa.Table, name: str, path: Path) -> pa.ChunkedArray:
    if name not in table.column_names:
        raise RecordingError(path, name, "column missing")
    col, want = table.column(name), CAPTURE_COLUMNS[name]
    if col.type != want:
        try:
            col = col.cast(want)
        except (pa.ArrowException, ValueError) as e:
            raise RecordingError(path, name, f"has type {col.type}, expected {want}: {e}") from None
    return col


def read_capture(path: Path, point_id: int) -> pa.Table:
    """The stored table of one capture, cast to `CAPTURE_COLUMNS`; RecordingError on anything else."""
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as e:
        raise RecordingError(path, "", f"unreadable parquet (truncated or corrupt?): {e}") from None
    version = (table.schema.metadata or {}).get(PARQUET_KEY)
    if version != str(RECORDING_SCHEMA).encode():
        raise RecordingError(path, f"parquet metadata {PARQUET_KEY.decode()}",
                             f"unsupported recording schema (this software reads {RECORDING_SCHEMA})", version)
    table = pa.table({name: _column(table, name, path) for name in CAPTURE_COLUMNS})
    if table.num_rows and pc.any(pc.not_equal(table.column("point_id"), point_id)).as_py():
        raise RecordingError(path, "point_id", f"rows of another point than {point_id}",
                             pc.unique(table.column("point_id")).to_pylist())
    if table.column("raw").null_count:
        raise RecordingError(path, "raw", "null CSI rows")
    return table
