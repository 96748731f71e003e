"""A run folder's meta.json: its schema, a new run's meta, validation, the errors, the folder's paths.

The format is documented in docs/recording-format.md.
"""

from __future__ import annotations

import errno as errno_codes
import hashlib
import json
import os
import platform
from datetime import datetime
from importlib import metadata
from pathlib import Path
from typing import Any

from collector.grid import Grid, GridError
from collector.grid_file import parse_grid

RECORDING_SCHEMA = 1
STATUSES = ("running", "interrupted", "complete", "aborted")
ORDER_NEG_FIRST = "lltf -26..-1,+1..+26"  # esp-radar's current sub-carrier table
ORDER_POS_FIRST = "lltf +1..+26,-26..-1"  # one older esp-radar version (docs/csi-formats.md#subcarrier-order)
ORDERS = (ORDER_NEG_FIRST, ORDER_POS_FIRST)
META_NAME, CAPTURES, CORRUPT_SUFFIX = "meta.json", "captures", ".corrupt"
_UNSET = object()


def shorten(value: Any, limit: int = 120) -> str:
    """repr(value), cut to `limit` characters: an error line must stay readable whatever the input held."""
    try:
        text = repr(value)
    except Exception:  # noqa: BLE001 - a value whose repr fails
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


class RecordingError(ValueError):
    """A recording is unreadable or a call was wrong: names the file, the field and the value."""

    def __init__(self, source: str | Path, fld: str, problem: str, value: Any = _UNSET):
        self.source, self.field, self.problem, self.value = str(source), fld, problem, value
        shown = "" if value is _UNSET else f" (got {shorten(value)})"
        super().__init__(f"{source}: {fld + ': ' if fld else ''}{problem}{shown}")


class RecordingWriteError(RecordingError):
    """Writing failed (disk full, permissions...); the files on disk are as they were before the call."""

    def __init__(self, source: str | Path, err: OSError):
        self.errno = err.errno
        name = errno_codes.errorcode.get(err.errno or 0, "")
        super().__init__(source, "", f"write failed{' (' + name + ')' if name else ''}: {err.strerror or err}; "
                                     "previous files left intact")


def grid_sha256(grid_dict: dict) -> str:
    """The content hash of a run's grid as stored in meta.json (canonical JSON)."""
    text = json.dumps(grid_dict, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def capture_path(run_dir: Path, point_id: int) -> Path:
    return Path(run_dir) / CAPTURES / f"point_{point_id:05d}.parquet"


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


def now() -> str:
    """The time stamp format of every meta.json field."""
    return datetime.now().astimezone().isoformat(timespec="milliseconds")


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("numpy", "pyarrow", "rerun-sdk", "ciuav"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def new_meta(name: str, created: datetime, grid: Grid, *, session: int, seed: int | None, drone: str,
             sensors: list[dict], subcarrier_order: str, notes: str) -> dict:
    """The meta.json of a run that has just started (nothing captured yet)."""
    return {
        "schema_version": RECORDING_SCHEMA, "name": name, "created": created.isoformat(timespec="milliseconds"),
        "updated": now(), "status": "running", "status_info": {}, "session": session, "seed": seed,
        "drone": drone, "sensors": sensors, "software": _versions(), "grid": grid.to_dict(),
        "csi": {"subcarrier_order": subcarrier_order, "compensated_on_sensor": None, "source_format": None,
                "raw": "int8 pairs, imaginary first, as printed by the sensor"},
        "progress": {"done": [], "missing_sensors": {}, "recaptures": [], "resumes": []},
        "notes": notes,
    }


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
    captures = progress.get("captures", {})
    if not isinstance(captures, dict) or not all(isinstance(v, dict) for v in captures.values()):
        raise RecordingError(source, "progress.captures", "must map point id -> {sha256, rows, ...}", captures)
    if "grid_sha256" in meta:
        want = _need(meta, "grid_sha256", str, source)
        if grid_sha256(meta["grid"]) != want:
            raise RecordingError(source, "grid", "differs from the grid this run was started with (its content "
                                                 "hash is not grid_sha256); captures are filed by that grid's "
                                                 "point ids, so it cannot change under a run")
    if not isinstance(progress.get("resumes", []), list):
        raise RecordingError(source, "progress.resumes", "must be a list", progress["resumes"])
    csi = _need(meta, "csi", dict, source)
    if _need(csi, "subcarrier_order", str, source, "csi") not in ORDERS:
        raise RecordingError(source, "csi.subcarrier_order", f"must be one of {ORDERS}", csi["subcarrier_order"])
    _need(csi, "compensated_on_sensor", (bool, type(None)), source, "csi")
    return grid


def read_meta(run_dir: Path) -> tuple[dict, Grid]:
    """The checked meta.json of a run folder and its grid."""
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


def check_sensors(sensors_meta: Any, source: Path) -> list[dict]:
    """The `sensors` list of a new run: ids, positions, simulated flags checked; address defaults to None."""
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
