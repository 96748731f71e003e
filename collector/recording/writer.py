"""Writing a run folder: `RunWriter` creates or resumes one and appends captures to it.

Every file is replaced atomically (`collector.atomic`), so a crash, Ctrl-C or kill -9 leaves either the
old file or the new one, never half of one; at worst a stray temporary file, which `RunWriter.open`
removes. A capture counts as done only once meta.json lists it, so a crash between the two means that
point is captured again on resume.
"""

from __future__ import annotations

import copy
import json
import logging
import os
from collections.abc import Iterable
from datetime import datetime
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from collector.atomic import atomic_write, leftover_temp_files
from collector.csi.frame import CsiFrame
from collector.grid import Grid, Target
from collector.recording.capture import capture_file_problem, capture_table
from collector.recording.meta import (
    CAPTURES,
    CORRUPT_SUFFIX,
    META_NAME,
    ORDER_NEG_FIRST,
    ORDERS,
    STATUSES,
    RecordingError,
    RecordingWriteError,
    capture_path,
    check_meta,
    check_sensors,
    new_meta,
    now,
    read_meta,
    safe_run_dir,
)

log = logging.getLogger(__name__)


def _write(path: Path, write: Any) -> None:
    try:
        atomic_write(path, write)
    except OSError as e:
        raise RecordingWriteError(path, e) from e


def _write_json(path: Path, data: dict) -> None:
    text = json.dumps(data, indent=1, sort_keys=False, allow_nan=False) + "\n"
    _write(path, lambda f: f.write(text.encode("utf-8")))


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
        sensors = check_sensors(sensors_meta, root)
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
        meta = new_meta(name, created, grid, session=session, seed=seed, drone=drone, sensors=sensors,
                        subcarrier_order=subcarrier_order, notes=notes)
        check_meta(meta, run_dir / META_NAME)
        _write_json(run_dir / META_NAME, meta)
        return cls(run_dir, meta, grid, [])

    @classmethod
    def open(cls, run_dir: Path) -> RunWriter:
        """Resume a run: remove crash leftovers, re-queue done points whose file is missing or unreadable."""
        run_dir = Path(run_dir)
        meta, grid = read_meta(run_dir)
        problems = []
        done, path = [], run_dir
        try:
            for path in [*leftover_temp_files(run_dir), *leftover_temp_files(run_dir / CAPTURES)]:
                path.unlink(missing_ok=True)
                log.info("removed leftover temporary file %s", path)
            for pid in meta["progress"]["done"]:
                path = capture_path(run_dir, pid)
                why = "missing" if not path.exists() else capture_file_problem(path)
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
        meta["progress"].setdefault("resumes", []).append({"time": now(), "problems": problems})
        writer = cls(run_dir, meta, grid, problems)
        writer._save(meta)
        return writer

    @property
    def meta(self) -> dict:
        return copy.deepcopy(self._meta)

    def done_points(self) -> set[int]:
        return set(self._meta["progress"]["done"])

    def _save(self, meta: dict) -> None:
        meta["updated"] = now()
        _write_json(self.run_dir / META_NAME, meta)  # raises before self._meta changes
        self._meta = meta

    def set_status(self, status: str, **info: Any) -> None:
        if status not in STATUSES:
            raise RecordingError(self.run_dir / META_NAME, "status", f"must be one of {', '.join(STATUSES)}", status)
        meta = self.meta
        meta["status"], meta["status_info"] = status, {"time": now(), **info}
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
        table = capture_table(path, target, frames, labels or {}, self._meta, attempt)
        _write(path, lambda f: pq.write_table(table, f, compression="zstd"))
        meta = self.meta
        prog, pid = meta["progress"], target.point_id
        if pid in prog["done"] or attempt > 1:
            prog["recaptures"].append({"point_id": pid, "attempt": attempt, "time": now()})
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
