"""Recorded runs on disk: one folder per run, `meta.json` plus one parquet file per captured point-height.

Every file is written under a temporary name in its own folder, fsynced and renamed over the old one,
so a crash, Ctrl-C or kill -9 leaves either the old file or the new one, never half of one; at worst a
stray temporary file, which `RunWriter.open` removes. A capture counts as done only once meta.json
lists it, so a crash between the two means that point is captured again on resume.
The format is documented in docs/recording-format.md.
"""

from __future__ import annotations

import copy
import errno as errno_codes
import json
import logging
import os
import platform
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields
from datetime import datetime
from importlib import metadata
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from collector.csi.frame import N_LLTF, CsiFrame
from collector.grid import Grid, GridError, Target, parse_grid

log = logging.getLogger(__name__)

RECORDING_SCHEMA = 1
STATUSES = ("running", "interrupted", "complete", "aborted")
ORDER_NEG_FIRST = "lltf -26..-1,+1..+26"  # esp-radar's current sub-carrier table
ORDER_POS_FIRST = "lltf +1..+26,-26..-1"  # one older esp-radar version (REFERENCE.md section 2)
ORDERS = (ORDER_NEG_FIRST, ORDER_POS_FIRST)
META_NAME, CAPTURES, TMP_SUFFIX, CORRUPT_SUFFIX = "meta.json", "captures", ".tmp", ".corrupt"
PARQUET_KEY = b"ciuav.recording_schema"
LABEL_FIELDS = ("pose_x", "pose_y", "pose_z", "pose_yaw", "pose_valid", "in_tolerance", "true_x", "true_y", "true_z")

# Column name -> arrow type, in file order. Nullable: agc/fft gains, pose_*, true_*.
COLUMNS: dict[str, pa.DataType] = {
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
SCHEMA = pa.schema(list(COLUMNS.items()), metadata={PARQUET_KEY: str(RECORDING_SCHEMA).encode()})
_FRAME_COLUMNS = ("sensor_id", "seq", "host_time", "timestamp", "rssi", "noise_floor", "agc_gain", "fft_gain",
                  "channel", "secondary_channel", "cwb", "first_word_invalid", "rate", "sig_mode", "mcs", "mac", "fmt")
_UNSET = object()


class RecordingError(ValueError):
    """A recording is unreadable or a call was wrong: names the file, the field and the value."""

    def __init__(self, source: str | Path, fld: str, problem: str, value: Any = _UNSET):
        self.source, self.field, self.problem, self.value = str(source), fld, problem, value
        shown = "" if value is _UNSET else f" (got {value!r})"
        super().__init__(f"{source}: {fld + ': ' if fld else ''}{problem}{shown}")


class RecordingWriteError(RecordingError):
    """Writing failed (disk full, permissions...); the files on disk are as they were before the call."""

    def __init__(self, source: str | Path, err: OSError):
        self.errno = err.errno
        name = errno_codes.errorcode.get(err.errno or 0, "")
        super().__init__(source, "", f"write failed{' (' + name + ')' if name else ''}: {err.strerror or err}; "
                                     "previous files left intact")


# ---------------------------------------------------------------------------------------------- CSI decode

def _lltf_byte_tables() -> np.ndarray:
    """Byte offset of the imaginary part of each output subcarrier (-26..-1, +1..+26), per raw layout kind.

    Kinds: 0 filtered 104 bytes in ORDER_NEG_FIRST, 1 filtered in ORDER_POS_FIRST, 2 full buffer with no
    secondary channel (LLTF entry k = subcarrier k, k - 64 above 31), 3 full buffer with a secondary channel
    (valid bytes {12,64} {66,118}: entries 6..31 and 33..58).
    """
    s = np.arange(N_LLTF)
    neg = s < 26
    pairs = [s, np.where(neg, s + 26, s - 26), np.where(neg, s + 38, s - 25), np.where(neg, s + 6, s + 7)]
    return 2 * np.stack(pairs)


_BYTE_TABLES = _lltf_byte_tables()
_PLUS_ONE = 26  # index of subcarrier +1: LLTF entry 1 lies in the invalid first word when there is no secondary


def raw_kind(length: np.ndarray, secondary: np.ndarray, order: str) -> np.ndarray:
    """Layout kind per row (see `_lltf_byte_tables`), -1 where the raw length is not decodable."""
    filtered = 0 if order == ORDER_NEG_FIRST else 1
    kind = np.where(secondary == 0, 2, 3)
    kind = np.where(length == 2 * N_LLTF, filtered, np.where(length >= 128, kind, -1))
    return kind


def decode_lltf(values: np.ndarray, offsets: np.ndarray, secondary: np.ndarray, first_word_invalid: np.ndarray,
                order: str = ORDER_NEG_FIRST) -> np.ndarray:
    """Raw int8 rows (flat `values`, `offsets` of N+1) -> (N, 52) complex64 in order -26..-1, +1..+26.

    Pairs are imaginary first. The invalid first word (buffer bytes 0..3) covers subcarrier +1 when there is
    no secondary channel; that entry becomes NaN. Raises ValueError on a length that is neither 104 nor a
    full buffer (>= 128 bytes).
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    lengths = np.diff(offsets)
    kind = raw_kind(lengths, np.asarray(secondary), order)
    if (kind < 0).any():
        bad = int(lengths[kind < 0][0])
        raise ValueError(f"raw CSI of {bad} bytes: expected {2 * N_LLTF} (LLTF only) or a full buffer (>= 128)")
    imag_at = offsets[:-1, None] + _BYTE_TABLES[kind]
    v = np.asarray(values).view(np.int8)
    out = np.empty(imag_at.shape, np.complex64)
    out.real, out.imag = v[imag_at + 1], v[imag_at]
    out[np.asarray(first_word_invalid, bool) & (np.asarray(secondary) == 0), _PLUS_ONE] = np.nan
    return out


# ---------------------------------------------------------------------------------------------- atomic files

def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_write(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """Write via a temporary file in the same folder, fsync, rename over `path`, fsync the folder."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}{TMP_SUFFIX}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as e:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass  # open() removes it later
        raise RecordingWriteError(path, e) from e


def _write_json(path: Path, data: dict) -> None:
    text = json.dumps(data, indent=1, sort_keys=False, allow_nan=False) + "\n"
    _atomic_write(path, lambda f: f.write(text.encode("utf-8")))


def safe_run_dir(root: Path, name: str) -> Path:
    """`root / name`, refusing names that could leave `root` or hide as a temporary file."""
    if not isinstance(name, str) or not name.strip():
        raise RecordingError(root, "run name", "must be a non-empty string", name)
    seps = {"/", "\\", os.sep} | ({os.altsep} if os.altsep else set())
    if any(s in name for s in seps) or "\0" in name or name.startswith(".") or Path(name).is_absolute():
        raise RecordingError(root, "run name", "must be a plain folder name (no '..', '/', '\\', leading '.')", name)
    path = Path(root) / name
    if path.resolve().parent != Path(root).resolve():
        raise RecordingError(root, "run name", "leaves the recordings folder", name)
    return path


def _now() -> str:
    return datetime.now().astimezone().isoformat(timespec="milliseconds")


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("numpy", "pyarrow", "rerun-sdk", "ciuav"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


# ---------------------------------------------------------------------------------------------- meta.json

def _need(d: dict, key: str, types: type | tuple, source: Path, where: str = "") -> Any:
    path = f"{where}.{key}" if where else key
    if key not in d:
        raise RecordingError(source, path, "missing")
    v = d[key]
    if isinstance(v, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise RecordingError(source, path, f"must be {types}", v)
    if not isinstance(v, types):
        raise RecordingError(source, path, f"must be of type {getattr(types, '__name__', types)}", v)
    return v


def check_meta(meta: Any, source: Path) -> Grid:
    """Validate a loaded meta.json; returns its grid. Raises RecordingError naming the field and value."""
    if not isinstance(meta, dict):
        raise RecordingError(source, "", "must hold a JSON object", type(meta).__name__)
    version = _need(meta, "schema_version", int, source)
    if version != RECORDING_SCHEMA:
        raise RecordingError(source, "schema_version", f"unsupported (this software reads {RECORDING_SCHEMA})",
                             version)
    try:
        grid = parse_grid(_need(meta, "grid", dict, source), f"{source}: grid")
    except GridError as e:
        raise RecordingError(source, f"grid.{e.key_path}", e.problem, e.value) from None
    for key, types in (("name", str), ("created", str), ("drone", str), ("session", int), ("seed", (int, type(None))),
                       ("notes", str), ("sensors", list), ("software", dict)):
        _need(meta, key, types, source)
    for i, s in enumerate(meta["sensors"]):
        _need(s if isinstance(s, dict) else {}, "id", int, source, f"sensors[{i}]")
    if _need(meta, "status", str, source) not in STATUSES:
        raise RecordingError(source, "status", f"must be one of {', '.join(STATUSES)}", meta["status"])
    progress = _need(meta, "progress", dict, source)
    ids = {t.point_id for t in grid.targets()}
    for i, pid in enumerate(_need(progress, "done", list, source, "progress")):
        if isinstance(pid, bool) or not isinstance(pid, int) or pid not in ids:
            raise RecordingError(source, f"progress.done[{i}]", "not a point id of this run's grid", pid)
    for key, miss in _need(progress, "missing_sensors", dict, source, "progress").items():
        if not key.isdigit() or not isinstance(miss, list) or not all(isinstance(m, int) for m in miss):
            raise RecordingError(source, f"progress.missing_sensors.{key}", "must map point id -> [sensor ids]", miss)
    _need(progress, "recaptures", list, source, "progress")
    if not isinstance(progress.get("resumes", []), list):
        raise RecordingError(source, "progress.resumes", "must be a list", progress["resumes"])
    csi = _need(meta, "csi", dict, source)
    if _need(csi, "subcarrier_order", str, source, "csi") not in ORDERS:
        raise RecordingError(source, "csi.subcarrier_order", f"must be one of {ORDERS}", csi["subcarrier_order"])
    _need(csi, "compensated_on_sensor", (bool, type(None)), source, "csi")
    return grid


def _read_meta(run_dir: Path) -> tuple[dict, Grid]:
    path = Path(run_dir) / META_NAME
    try:
        meta = json.loads(path.read_text(encoding="utf-8"), parse_constant=_reject_constant)
    except FileNotFoundError:
        raise RecordingError(path, "", "missing: not a recording folder") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:  # JSONDecodeError is a ValueError
        raise RecordingError(path, "", f"unreadable or not valid JSON: {e}") from None
    return meta, check_meta(meta, path)


def _reject_constant(name: str) -> None:
    raise ValueError(f"{name} is not a JSON number (this file is written without NaN or Infinity)")


def _check_sensors(sensors_meta: Any, source: Path) -> list[dict]:
    if not isinstance(sensors_meta, list) or not sensors_meta:
        raise RecordingError(source, "sensors_meta", "must be a non-empty list of dicts", sensors_meta)
    out = []
    for i, s in enumerate(sensors_meta):
        d = dict(s) if isinstance(s, dict) else {}
        _need(d, "id", int, source, f"sensors_meta[{i}]")
        pos = _need(d, "position", (list, tuple), source, f"sensors_meta[{i}]")
        if len(pos) != 3:
            raise RecordingError(source, f"sensors_meta[{i}].position", "must hold 3 numbers", pos)
        _need(d, "simulated", bool, source, f"sensors_meta[{i}]")
        d.setdefault("address", None)
        d["position"] = [float(p) for p in pos]
        out.append(d)
    return out


# ---------------------------------------------------------------------------------------------- writer

def capture_path(run_dir: Path, point_id: int) -> Path:
    return Path(run_dir) / CAPTURES / f"point_{point_id:05d}.parquet"


def _check_capture_file(path: Path) -> str | None:
    """None when the file is a complete capture of this schema, else why not."""
    try:
        md = pq.read_metadata(path)
    except (OSError, pa.ArrowException) as e:
        return f"unreadable parquet ({e})"
    version = (md.metadata or {}).get(PARQUET_KEY)
    if version != str(RECORDING_SCHEMA).encode():
        return f"wrong or missing {PARQUET_KEY.decode()} in parquet metadata (got {version!r})"
    return None


class RunWriter:
    """Appends captures to one run folder; every call leaves the folder consistent on disk."""

    def __init__(self, run_dir: Path, meta: dict, grid: Grid, problems: list[str]):
        self.run_dir, self._meta, self.grid, self.problems = Path(run_dir), meta, grid, problems
        self._targets = {t.point_id: t for t in grid.targets()}

    @classmethod
    def create(cls, root: Path, grid: Grid, *, session: int, seed: int | None, drone: str, sensors_meta: list[dict],
               name: str | None = None, subcarrier_order: str = ORDER_NEG_FIRST, notes: str = "") -> RunWriter:
        """Start a new run folder (`<date>_<time>_<grid>_s<session>` unless `name` is given)."""
        root = Path(root)
        if isinstance(session, bool) or not isinstance(session, int) or session < 0:
            raise RecordingError(root, "session", "must be an integer >= 0", session)
        if subcarrier_order not in ORDERS:
            raise RecordingError(root, "subcarrier_order", f"must be one of {ORDERS}", subcarrier_order)
        sensors = _check_sensors(sensors_meta, root)
        created = datetime.now().astimezone()
        name = name or f"{created:%Y-%m-%d_%H%M%S}_{grid.name}_s{session}"
        run_dir = safe_run_dir(root, name)
        try:
            root.mkdir(parents=True, exist_ok=True)
            run_dir.mkdir()
            (run_dir / CAPTURES).mkdir()
        except FileExistsError:
            raise RecordingError(run_dir, "", "run folder already exists (resume it with RunWriter.open)") from None
        except OSError as e:
            raise RecordingWriteError(run_dir, e) from e
        meta = {
            "schema_version": RECORDING_SCHEMA, "name": name, "created": created.isoformat(timespec="milliseconds"),
            "updated": _now(), "status": "running", "status_info": {}, "session": session, "seed": seed,
            "drone": drone, "sensors": sensors, "software": _versions(), "grid": grid.to_dict(),
            "csi": {"subcarrier_order": subcarrier_order, "compensated_on_sensor": None, "source_format": None,
                    "raw": "int8 pairs, imaginary first, as printed by the sensor"},
            "progress": {"done": [], "missing_sensors": {}, "recaptures": [], "resumes": []},
            "notes": notes,
        }
        check_meta(meta, run_dir / META_NAME)
        _write_json(run_dir / META_NAME, meta)
        return cls(run_dir, meta, grid, [])

    @classmethod
    def open(cls, run_dir: Path) -> RunWriter:
        """Resume a run: remove crash leftovers, re-queue done points whose file is missing or unreadable."""
        run_dir = Path(run_dir)
        meta, grid = _read_meta(run_dir)
        problems = []
        done, path = [], run_dir
        try:
            for path in [*run_dir.glob(f".*{TMP_SUFFIX}"), *(run_dir / CAPTURES).glob(f".*{TMP_SUFFIX}")]:
                path.unlink(missing_ok=True)
                log.info("removed leftover temporary file %s", path)
            for pid in meta["progress"]["done"]:
                path = capture_path(run_dir, pid)
                why = "missing" if not path.exists() else _check_capture_file(path)
                if why is None:
                    done.append(pid)
                    continue
                problems.append(f"{path}: listed as done but {why}; point {pid} re-queued")
                if path.exists():
                    os.replace(path, path.with_name(path.name + CORRUPT_SUFFIX))
        except OSError as e:
            raise RecordingWriteError(path, e) from e
        for p in problems:
            log.warning(p)
        meta["progress"]["done"] = done
        meta["progress"].setdefault("resumes", []).append({"time": _now(), "problems": problems})
        writer = cls(run_dir, meta, grid, problems)
        writer._save(meta)
        return writer

    @property
    def meta(self) -> dict:
        return copy.deepcopy(self._meta)

    def done_points(self) -> set[int]:
        return set(self._meta["progress"]["done"])

    def _save(self, meta: dict) -> None:
        meta["updated"] = _now()
        _write_json(self.run_dir / META_NAME, meta)  # raises before self._meta changes
        self._meta = meta

    def set_status(self, status: str, **info: Any) -> None:
        if status not in STATUSES:
            raise RecordingError(self.run_dir / META_NAME, "status", f"must be one of {', '.join(STATUSES)}", status)
        meta = self.meta
        meta["status"], meta["status_info"] = status, {"time": _now(), **info}
        self._save(meta)

    def update(self, **meta_fields: Any) -> None:
        """Set free-form top-level fields (notes, drone info...); the structural ones are refused."""
        meta = self.meta
        for key, value in meta_fields.items():
            if key in ("schema_version", "grid", "progress", "csi", "created", "name", "status", "session"):
                raise RecordingError(self.run_dir / META_NAME, key, "is managed by RunWriter; not settable", value)
            meta[key] = value
        try:
            json.dumps(meta, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise RecordingError(self.run_dir / META_NAME, ",".join(meta_fields),
                                 f"not JSON-serialisable: {e}") from None
        self._save(meta)

    def write_capture(self, target: Target, frames: list[CsiFrame], labels: dict[str, Any] | None = None,
                      missing_sensors: Iterable[int] = (), attempt: int = 1) -> Path:
        """Write (or atomically replace) the capture of one point-height, then mark it done in meta.json."""
        path = capture_path(self.run_dir, target.point_id)
        if self._targets.get(target.point_id) != target:
            raise RecordingError(path, "target", "is not a target of this run's grid", target)
        table = _capture_table(path, target, frames, labels or {}, self._meta, attempt)
        _atomic_write(path, lambda f: pq.write_table(table, f, compression="zstd"))
        meta = self.meta
        prog, pid = meta["progress"], target.point_id
        if pid in prog["done"] or attempt > 1:
            prog["recaptures"].append({"point_id": pid, "attempt": attempt, "time": _now()})
        prog["done"] = sorted(set(prog["done"]) | {pid})
        prog["missing_sensors"][str(pid)] = sorted(int(s) for s in missing_sensors)
        csi = meta["csi"]
        seen = sorted(set(csi.get("compensated_seen", [])) | {bool(f.compensated) for f in frames})
        csi["compensated_seen"] = seen
        csi["compensated_on_sensor"] = seen[0] if len(seen) == 1 else None  # None: mixed, or nothing yet
        fmts = sorted({f.fmt for f in frames} | set(filter(None, (csi["source_format"] or "").split(","))))
        csi["source_format"] = ",".join(fmts) or None
        self._save(meta)
        return path


def _capture_table(path: Path, t: Target, frames: list[CsiFrame], labels: dict, meta: dict, attempt: int) -> pa.Table:
    n = len(frames)
    cols: dict[str, Any] = {k: [getattr(f, k) for f in frames] for k in _FRAME_COLUMNS}
    cols["compensated"] = [bool(f.compensated) for f in frames]
    raws = []
    for i, f in enumerate(frames):
        r = np.asarray(f.raw).ravel()
        if r.dtype != np.int8 and (r.size and (r.min() < -128 or r.max() > 127) or r.dtype.kind not in "iu"):
            raise RecordingError(path, f"frames[{i}].raw", "must hold int8 values", r.dtype)
        raws.append(r.astype(np.int8))
    offsets = np.concatenate([[0], np.cumsum([r.size for r in raws])]).astype(np.int32)
    kinds = raw_kind(np.diff(offsets), np.asarray(cols["secondary_channel"], dtype=np.int64),
                     meta["csi"]["subcarrier_order"])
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
            cols[key] = pa.nulls(n, COLUMNS[key])
            continue
        a = np.asarray(v, dtype=bool if COLUMNS[key] == pa.bool_() else np.float64)
        if a.shape != (n,):
            raise RecordingError(path, f"labels.{key}", f"must hold one value per frame ({n})", a.shape)
        cols[key] = a
    const = {"session": meta["session"], "point_id": t.point_id, "ix": t.ix, "iy": t.iy, "iz": t.iz,
             "target_x": t.x, "target_y": t.y, "target_z": t.z, "attempt": attempt}
    for key, v in const.items():
        cols[key] = np.full(n, v, dtype=COLUMNS[key].to_pandas_dtype())
    try:
        arrays = [pa.array(cols[k], type=typ) if not isinstance(cols[k], pa.Array) else cols[k]
                  for k, typ in COLUMNS.items()]
    except (pa.ArrowException, TypeError, ValueError) as e:
        raise RecordingError(path, "frames", f"a field does not fit its column type: {e}") from None
    return pa.Table.from_arrays(arrays, schema=SCHEMA)


# ---------------------------------------------------------------------------------------------- reader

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


def _column(table: pa.Table, name: str, path: Path) -> pa.ChunkedArray:
    if name not in table.column_names:
        raise RecordingError(path, name, "column missing")
    col, want = table.column(name), COLUMNS[name]
    if col.type != want:
        try:
            col = col.cast(want)
        except (pa.ArrowException, ValueError) as e:
            raise RecordingError(path, name, f"has type {col.type}, expected {want}: {e}") from None
    return col


def _read_capture(path: Path, point_id: int) -> pa.Table:
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as e:
        raise RecordingError(path, "", f"unreadable parquet (truncated or corrupt?): {e}") from None
    version = (table.schema.metadata or {}).get(PARQUET_KEY)
    if version != str(RECORDING_SCHEMA).encode():
        raise RecordingError(path, f"parquet metadata {PARQUET_KEY.decode()}",
                             f"unsupported recording schema (this software reads {RECORDING_SCHEMA})", version)
    table = pa.table({name: _column(table, name, path) for name in COLUMNS})
    if table.num_rows and pc.any(pc.not_equal(table.column("point_id"), point_id)).as_py():
        raise RecordingError(path, "point_id", f"rows of another point than {point_id}",
                             pc.unique(table.column("point_id")).to_pylist())
    if table.column("raw").null_count:
        raise RecordingError(path, "raw", "null CSI rows")
    return table


def _to_frames(table: pa.Table, order: str, run: int, source: Path) -> Frames:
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
                                     order))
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


def read_run(run_dir: Path, run_index: int = 0) -> Run:
    """Load the done captures of one run (files present but not listed as done are ignored)."""
    run_dir = Path(run_dir)
    meta, grid = _read_meta(run_dir)
    tables = [_read_capture(capture_path(run_dir, pid), pid) for pid in sorted(meta["progress"]["done"])]
    table = pa.concat_tables(tables) if tables else SCHEMA.empty_table()
    frames = _to_frames(table, meta["csi"]["subcarrier_order"], run_index, run_dir / CAPTURES)
    frames.meta, frames.run_dirs = [meta], [run_dir]
    return Run(run_dir, meta, grid, frames)


def read_runs(dirs: Iterable[Path]) -> Frames:
    """Load many runs into one Frames; `frames.run` indexes `frames.meta` and `frames.run_dirs`."""
    runs = [read_run(d, i) for i, d in enumerate(dirs)]
    if not runs:
        return _to_frames(SCHEMA.empty_table(), ORDER_NEG_FIRST, 0, Path("."))
    arrays = {f.name: np.concatenate([getattr(r.frames, f.name) for r in runs])
              for f in fields(Frames) if f.name not in ("meta", "run_dirs")}
    return Frames(**arrays, meta=[r.meta for r in runs], run_dirs=[r.path for r in runs])
