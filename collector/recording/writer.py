"""Writing a run folder: `RunWriter` creates or resumes one and appends captures to it.

Every file is replaced atomically (`collector.atomic`), so a crash, Ctrl-C or kill -9 leaves either the
old file or the new one, never half of one; at worst a stray temporary file, which `RunWriter.open`
removes. A capture counts as done only once meta.json lists it, so a crash between the two means that
point is captured again on resume. Each capture's sha256, frame count and per-sensor counters go into
meta.json (`progress.captures`); a resume verifies every kept capture against them in full. One writer per
folder at a time (`collector.recording.lock`), and the grid may not change under a run (`grid_sha256`).
"""

from __future__ import annotations

import copy
import itertools
import json
import logging
import os
import re
from collections.abc import Iterable
from datetime import datetime
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from collector.atomic import atomic_write, leftover_temp_files
from collector.csi.frame import CsiFrame
from collector.grid import Grid, Target
from collector.recording import lock
from collector.recording.capture import CAPTURE_SCHEMA, capture_table, file_sha256, verify_capture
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
    grid_sha256,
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


def json_text(data: Any, levels: int = 3, indent: str = "") -> str:
    """JSON with the objects of the first `levels` levels one member a line and everything deeper compact: a
    capture's record in meta.json is one line. `json.dumps(indent=...)` runs the pure-Python encoder over the
    whole file, which grows with every capture (a 5x5 run rewrites it 605 times); this uses the C one."""
    if levels <= 0 or not isinstance(data, dict) or not data:
        return json.dumps(data, allow_nan=False, separators=(", ", ": "))
    inner = indent + " "
    body = ",\n".join(f"{inner}{json.dumps(str(k))}: {json_text(v, levels - 1, inner)}" for k, v in data.items())
    return "{\n" + body + "\n" + indent + "}"


def _write_json(path: Path, data: dict) -> None:
    text = json_text(data) + "\n"
    _write(path, lambda f: f.write(text.encode("utf-8")))


class RunWriter:
    """Appends captures to one run folder; every call leaves the folder consistent on disk."""

    def __init__(self, run_dir: Path, meta: dict, grid: Grid, problems: list[str]):
        self.run_dir, self._meta, self.grid, self.problems = Path(run_dir), meta, grid, problems
        self._targets = {t.point_id: t for t in grid.targets()}
        self._locked = True  # the caller took the folder's lock

    def close(self) -> None:
        """Release the run folder's lock (also released when the process ends, however it ends)."""
        if self._locked:
            self._locked = False
            lock.release(self.run_dir)

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def is_complete(self) -> bool:
        return set(self._targets) <= self.done_points()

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
        # The grid's name goes into a folder name: only plain characters (a newline or a slash never does).
        plain = re.sub(r"[^A-Za-z0-9_+-]+", "_", grid.name).strip("_")[:64] or "grid"
        name = name or f"{created:%Y-%m-%d_%H%M%S}_{plain}_s{session}"
        run_dir = safe_run_dir(root, name)
        if root.exists() and not root.is_dir():
            raise RecordingError(root, "", "is a file, not a folder to write runs into")
        meta = new_meta(name, created, grid, session=session, seed=seed, drone=drone, sensors=sensors,
                        subcarrier_order=subcarrier_order, notes=notes)
        meta["grid_sha256"] = grid_sha256(meta["grid"])
        check_meta(meta, run_dir / META_NAME)  # before any folder is made
        try:
            root.mkdir(parents=True, exist_ok=True)
            run_dir.mkdir()
            (run_dir / CAPTURES).mkdir()
        except FileExistsError:
            raise RecordingError(run_dir, "", "run folder already exists (carry it on with collect --resume)") \
                from None
        except OSError as e:
            raise RecordingWriteError(run_dir, e) from e
        lock.acquire(run_dir)
        try:
            _write_json(run_dir / META_NAME, meta)
        except BaseException:
            lock.release(run_dir)
            raise
        return cls(run_dir, meta, grid, [])

    @classmethod
    def open(cls, run_dir: Path) -> RunWriter:
        """Resume a run: remove crash leftovers, re-queue done points whose file is missing or unreadable."""
        run_dir = Path(run_dir)
        read_meta(run_dir)  # a folder that is not a run is refused before anything is written into it
        lock.acquire(run_dir)
        try:
            return cls._open_locked(run_dir)
        except BaseException:
            lock.release(run_dir)
            raise

    @classmethod
    def _open_locked(cls, run_dir: Path) -> RunWriter:
        meta, grid = read_meta(run_dir)  # again: another writer may have changed it before we held the lock
        problems = []
        done, path = [], run_dir
        targets = {t.point_id: t for t in grid.targets()}
        records = meta["progress"].get("captures", {})
        try:
            for path in [*leftover_temp_files(run_dir), *leftover_temp_files(run_dir / CAPTURES)]:
                path.unlink(missing_ok=True)
                log.info("removed leftover temporary file %s", path)
            for pid in meta["progress"]["done"]:
                path = capture_path(run_dir, pid)
                why = verify_capture(path, targets[pid], records.get(str(pid)))
                if why is None:
                    done.append(pid)
                    continue
                problems.append(f"{path}: listed as done but {why}; point {pid} re-queued")
                records.pop(str(pid), None)
                if path.exists():
                    os.replace(path, path.with_name(path.name + CORRUPT_SUFFIX))
        except OSError as e:
            raise RecordingWriteError(path, e) from e
        for p in problems:
            log.warning(p)
        meta["progress"]["done"] = done
        if records:
            meta["progress"]["captures"] = records
        meta["progress"].setdefault("resumes", []).append({"time": now(), "problems": problems})
        writer = cls(run_dir, meta, grid, problems)
        writer._save(meta)
        return writer

    @property
    def meta(self) -> dict:
        return copy.deepcopy(self._meta)

    def _progress_copy(self) -> dict:
        """The meta a capture changes, copied as deep as `write_capture` writes into it (its progress and csi),
        the rest shared: a deep copy of a whole 5x5 run's meta for every capture costs more than its parquet."""
        meta = {**self._meta, "csi": {**self._meta["csi"]}}
        prog = meta["progress"] = {**self._meta["progress"]}
        for key, value in prog.items():
            prog[key] = list(value) if isinstance(value, list) else {**value} if isinstance(value, dict) else value
        return meta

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
                      missing_sensors: Iterable[int] = (), attempt: int = 1, info: dict | None = None) -> Path:
        """Write (or atomically replace) the capture of one point-height, then mark it done in meta.json with
        its sha256, frame count and `info` (the mission's per-sensor counts: frames, short, client counters)."""
        return self.write_capture_chunks(target, [(frames, labels or {})], missing_sensors, attempt, info)

    def write_capture_chunks(self, target: Target, chunks: Iterable[tuple[list[CsiFrame], dict[str, Any]]],
                             missing_sensors: Iterable[int] = (), attempt: int = 1, info: dict | None = None) -> Path:
        """`write_capture` of frames that come in (frames, labels) chunks, each written as row groups and then
        dropped, so memory holds one chunk however long the capture (an import of a big log)."""
        path = capture_path(self.run_dir, target.point_id)
        if self._targets.get(target.point_id) != target:
            raise RecordingError(path, "target", "is not a target of this run's grid", target)
        chunks = iter(chunks)
        first = next(chunks, ([], {}))
        # A bad value in the first chunk (the only one, for a mission's capture) fails before anything is written.
        table = capture_table(path, target, first[0], first[1] or {}, self._meta, attempt)
        old = self._meta["progress"].get("captures", {}).get(str(target.point_id))
        if old is not None and target.point_id in self.done_points():
            # Replacing a done capture: a crash between the file's rename and meta.json's update leaves a new,
            # whole file under the old hash. Say so first; verification then falls back to the full read.
            meta = self._progress_copy()
            records = meta["progress"]["captures"]
            records[str(target.point_id)] = {**records[str(target.point_id)], "replacing": True}
            self._save(meta)
        compensated, fmts = set(), set()
        rows, second = table.num_rows, next(chunks, None)

        def seen(frames: list[CsiFrame]) -> None:
            compensated.update(bool(fr.compensated) for fr in frames)
            fmts.update(fr.fmt for fr in frames)

        def write(f: Any) -> None:  # more than one chunk: row groups appended, one chunk in memory at a time
            nonlocal rows
            with pq.ParquetWriter(f, CAPTURE_SCHEMA, compression="zstd") as out:
                out.write_table(table)
                for frames, labels in itertools.chain([second], chunks):
                    part = capture_table(path, target, frames, labels or {}, self._meta, attempt)
                    out.write_table(part)
                    rows += part.num_rows
                    seen(frames)

        seen(first[0])
        if second is None:  # one chunk (a mission's capture): one table, one write
            _write(path, lambda f: pq.write_table(table, f, compression="zstd"))
        else:
            _write(path, write)
        try:
            digest = file_sha256(path)
        except OSError as e:
            raise RecordingWriteError(path, e) from e
        meta = self._progress_copy()
        prog, pid = meta["progress"], target.point_id
        prog.setdefault("captures", {})[str(pid)] = {"sha256": digest, "rows": rows, "attempt": attempt,
                                                     "time": now(), **(info or {})}
        if pid in prog["done"] or attempt > 1:
            prog["recaptures"].append({"point_id": pid, "attempt": attempt, "time": now()})
        prog["done"] = sorted(set(prog["done"]) | {pid})
        prog["missing_sensors"][str(pid)] = sorted(int(s) for s in missing_sensors)
        csi = meta["csi"]
        seen = sorted(set(csi.get("compensated_seen", [])) | compensated)
        csi["compensated_seen"] = seen
        csi["compensated_on_sensor"] = seen[0] if len(seen) == 1 else None  # None: mixed, or nothing yet
        fmts = sorted(fmts | set(filter(None, (csi["source_format"] or "").split(","))))
        csi["source_format"] = ",".join(fmts) or None
        self._save(meta)
        return path
