"""Raw esp-csi / esp-radar / ESP32-CSI-Tool logs -> a CiUAV run: one file per sensor and position.

A whole session comes in one call (`import_session`, `localize import esp-csi --manifest`): the run's grid
is synthesized once from every position (`import_grid.py`), then each position's files are read and
written as that point's capture, one point at a time. A file is read block by block and staged on disk
(`import_log.py`), then the capture is written from the staged rows chunk by chunk, so memory holds one block
or chunk, never a file, a position's frames or the session's. Repeated imports into one run add to it; a
position outside the run's grid grows the grid once and rebuilds the run (`rebuild.py`).

Clock: a file whose every line carries the host's wall clock (Espressif's desktop tool) keeps it as
host_time; otherwise sensors share no clock, so frames are paired by index: host_time = index / rate of
the point (fixed by its first import: `rate_hz`, else the file's microsecond timestamps, else 50 Hz),
continuing after the sensor's frames already at the point.
"""

from __future__ import annotations

import csv
import logging
import math
import tempfile
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from tqdm import tqdm

from collector.csi.blocks import BLOCK_BYTES
from collector.csi.frame import CsiFrame
from collector.recording import META_NAME, RunWriter
from localization.import_grid import (
    DECIMALS,
    DEFAULT_RATE_HZ,
    QUANTUM,
    ImporterError,
    check_position,
    check_sensor,
    pose_labels,
    position_key,
    sensors_meta,
    synthesize_grid,
    targets_by_position,
)
from localization.import_log import StagedLog, frames_of, stage_log
from localization.rebuild import point_chunks, rebuild, recover, sensor_counts

log = logging.getLogger(__name__)

MANIFEST_COLUMNS = ("file", "sensor", "x", "y", "z", "session")
CHUNK_ROWS = 8192  # frames per chunk of a capture being written: what memory holds of it at a time


@dataclass
class Entry:
    """One manifest row: a log file, its sensor and the drone's position while it was recorded."""

    file: Path
    sensor: int
    position: tuple[float, float, float]
    session: int


def read_manifest(path: Path) -> list[Entry]:
    """Rows of a manifest CSV (file, sensor, x, y, z, session); files relative to the manifest's folder."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise ImporterError(f"{path}: cannot read the manifest: {e}") from None
    rows = csv.DictReader(text.splitlines())
    missing = [c for c in MANIFEST_COLUMNS if c not in (rows.fieldnames or [])]
    if missing:
        raise ImporterError(f"{path}: manifest needs the columns {','.join(MANIFEST_COLUMNS)} "
                            f"(missing {','.join(missing)}; got {rows.fieldnames})")
    entries = []
    for row in rows:
        where = f"{path} line {rows.line_num}"
        values = {}
        for col in MANIFEST_COLUMNS[1:]:
            text_value = (row.get(col) or "").strip()
            try:
                values[col] = int(text_value) if col in ("sensor", "session") else float(text_value)
            except ValueError:
                raise ImporterError(f"{where}: {col} must be a number (got {text_value[:40]!r})") from None
        if values["session"] < 0:
            raise ImporterError(f"{where}: session must be >= 0 (got {values['session']})")
        file = Path((row.get("file") or "").strip())
        if not str(file) or str(file) == ".":
            raise ImporterError(f"{where}: file is empty")
        entries.append(Entry(file if file.is_absolute() else path.parent / file, check_sensor(values["sensor"], where),
                             check_position((values["x"], values["y"], values["z"]), where), values["session"]))
    if not entries:
        raise ImporterError(f"{path}: the manifest lists no files")
    return entries


def _point_key(key: tuple[int, int, int]) -> str:
    return ",".join(f"{v * QUANTUM:.4f}" for v in key)


def _open_or_create(out: Path, keys: list[tuple[int, int, int]], sensors: set[int], session: int, rate: float,
                    frames: int, channel: int, source: str) -> RunWriter:
    """The run `out` with a grid holding every position in `keys` (created, opened, or grown and rebuilt once)."""
    recover(out)
    positions = np.round(np.array(keys, dtype=np.float64) * QUANTUM, DECIMALS)
    if not (out / META_NAME).exists():
        grid = synthesize_grid(positions, "imported-esp-csi", sorted({1, 2, 3} | sensors), rate, frames, source,
                               channel)
        writer = RunWriter.create(out.parent, grid, session=session, seed=None, drone="none (imported)",
                                  sensors_meta=sensors_meta(grid), name=out.name,
                                  notes="imported from esp-csi / ESP32-CSI-Tool logs; sensors paired by frame index "
                                        "(or by the logs' wall clock)")
        writer.update(importer={"kind": "esp-csi", "sensor_positions_known": False, "points": {}, "imports": []})
        return writer
    writer = RunWriter.open(out)
    if writer.meta["session"] != session:
        raise ImporterError(f"{out}: the run is session {writer.meta['session']}, not {session}")
    grid = writer.grid
    known = {s.id for s in grid.room.sensors}
    have = targets_by_position(grid)
    if all(k in have for k in keys) and sensors <= known:
        return writer
    done = [t.xyz for t in grid.targets() if t.point_id in writer.done_points()]
    new_grid = synthesize_grid(np.vstack([np.array(done).reshape(-1, 3), positions]), grid.name,
                               sorted(known | sensors), grid.capture.rate_hz, grid.capture.frames, source, grid.channel)
    log.info("%s: grid extended for %d new position(s); run rebuilt", out, sum(k not in have for k in keys))
    return rebuild(writer, new_grid, out)


def import_session(entries: Iterable[Entry], out: Path, rate_hz: float | None = None, progress: bool = False,
                   block_bytes: int | None = None) -> Path:
    """Every entry's log into run `out` (created or extended): one capture per position, written once.
    `block_bytes` (default BLOCK_BYTES): text parsed at a time; with CHUNK_ROWS it bounds the memory, whatever
    the files' sizes."""
    entries, out = list(entries), Path(out)
    if not entries:
        raise ImporterError("import: no files given")
    if rate_hz is not None and not (math.isfinite(rate_hz) and 0 < rate_hz <= 1000):
        raise ImporterError(f"rate_hz must be in (0, 1000] Hz (got {rate_hz})")
    sessions = sorted({e.session for e in entries})
    if len(sessions) > 1:
        raise ImporterError(f"{entries[0].file}: one run holds one session; the files name sessions {sessions}: "
                            "import each session into its own run")
    by_point: dict[tuple[int, int, int], list[Entry]] = {}
    for e in entries:
        by_point.setdefault(position_key(e.position), []).append(e)
    keys = list(by_point)
    out.parent.mkdir(parents=True, exist_ok=True)
    # Staged rows go beside the run (same disk as the capture they become), never into a RAM-backed /tmp.
    with tempfile.TemporaryDirectory(prefix=f".{out.name}.import-", dir=out.parent) as scratch:
        def stage(point: list[Entry]) -> list[StagedLog]:
            return [stage_log(e.file, e.sensor, Path(scratch), block_bytes or BLOCK_BYTES) for e in point]

        first = stage(by_point[keys[0]])  # also fixes the grid's rate and channel
        first_rate = rate_hz or first[0].file_rate_hz or DEFAULT_RATE_HZ
        channels = sum((s.channels for s in first), start=Counter())
        channel = max(channels.items(), key=lambda kv: (kv[1], -kv[0]))[0]  # the most common, the lowest of ties
        writer = _open_or_create(out, keys, {e.sensor for e in entries}, sessions[0], first_rate,
                                 max(len(s) for s in first), channel, str(entries[0].file))
        importer = writer.meta.get("importer", {})
        by_pos = targets_by_position(writer.grid)
        all_sensors = {s.id for s in writer.grid.room.sensors}
        bar = tqdm(total=len(keys), unit="position", desc=f"import {out.name}", disable=not progress, leave=False)
        with bar:
            for k, key in enumerate(keys):
                logs = first if k == 0 else stage(by_point[key])
                _write_point(writer, by_pos[key], key, logs, rate_hz, importer, all_sensors, out)
                for slog in logs:
                    slog.staged.unlink()  # the scratch folder holds one position's files at a time
                bar.update(1)
        writer.update(importer=importer)
        writer.set_status("complete", importer="esp-csi")
    return out


def _write_point(writer: RunWriter, target, key: tuple[int, int, int], logs: list[StagedLog],
                 rate_hz: float | None, importer: dict, all_sensors: set[int], out: Path) -> None:
    file_rate = rate_hz or logs[0].file_rate_hz
    point = importer.setdefault("points", {}).setdefault(_point_key(key), {"rate_hz": file_rate or DEFAULT_RATE_HZ})
    rate = float(point["rate_hz"])
    done = target.point_id in writer.done_points()
    have = sensor_counts(out, target.point_id) if done else {}  # frames per sensor already at the point
    xyz = np.round(np.array(key, dtype=np.float64) * QUANTUM, DECIMALS)
    starts = []
    for slog in logs:
        starts.append(have.get(slog.sensor, 0))
        have[slog.sensor] = starts[-1] + len(slog)
        st = slog.stats
        report = {"file": str(slog.path), "sensor": slog.sensor, "position": xyz.round(4).tolist(),
                  "point_id": target.point_id, "frames": len(slog), "raw_rebuilt": slog.rebuilt,
                  "clock": "wall clock" if slog.wall_clock else "index / rate",
                  "file_rate_hz": slog.file_rate_hz, "rate_hz_used": rate,
                  "stats": {f.name: getattr(st, f.name) for f in fields(st) if getattr(st, f.name)}
                  | {"parsed": st.parsed, "skipped": st.skipped}}
        importer.setdefault("imports", []).append(report)
        log.debug("imported %s: %s", slog.path, report)

    def chunks() -> Iterator[tuple[list[CsiFrame], dict]]:
        if done:
            yield from ((frames, pose_labels(pose)) for frames, pose in point_chunks(out, target.point_id, CHUNK_ROWS))
        for slog, start in zip(logs, starts, strict=True):
            for first, batch in slog.chunks(CHUNK_ROWS):
                n = batch.num_rows
                host = (batch.column("host_time").to_numpy() if slog.wall_clock
                        else (start + first + np.arange(n)) / rate)
                yield frames_of(batch, slog.sensor, host), pose_labels(np.tile(xyz, (n, 1)))

    writer.write_capture_chunks(target, chunks(), missing_sensors=sorted(all_sensors - set(have)))


def import_esp_csi(files: list[Path], position: tuple[float, float, float], out: Path, sensor: int | None = None,
                   session: int = 0, rate_hz: float | None = None, block_bytes: int | None = None) -> Path:
    """Raw CSI logs (one sensor each, at `position`) -> frames of that point in run `out` (created or extended).

    Sensor id per file: `sensor`, else 1, 2, 3... in file order. Per-file ParseStats are kept in meta
    `importer.imports`.
    """
    if not files:
        raise ImporterError("import_esp_csi: no files given")
    pos = check_position(position, "--position")
    ids = [check_sensor(sensor, "--sensor") if sensor is not None else i + 1 for i in range(len(files))]
    return import_session([Entry(Path(f), s, pos, session) for f, s in zip(files, ids, strict=True)], out, rate_hz,
                          block_bytes=block_bytes)
