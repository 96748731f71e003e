"""Raw esp-csi / esp-radar / ESP32-CSI-Tool logs -> a CiUAV run: one file per sensor and position.

A whole session comes in one call (`import_session`, `localize import esp-csi --manifest`): the run's grid
is synthesized once from every position (`import_grid.py`), then each position's files are read and
written as that point's capture, one point at a time, so memory holds one position's frames, never the
session's. A file is read block by block (`parse_stream`); what is kept per frame is the few numbers and
the raw bytes a recording stores. Repeated imports into one run add to it; a position outside the run's
grid grows the grid once and rebuilds the run (`rebuild.py`).

Clock: a file whose every line carries the host's wall clock (Espressif's desktop tool) keeps it as
host_time; otherwise sensors share no clock, so frames are paired by index: host_time = index / rate of
the point (fixed by its first import: `rate_hz`, else the file's microsecond timestamps, else 50 Hz),
continuing after the sensor's frames already at the point.
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from tqdm import tqdm

from collector.csi.batch import CsiBatch
from collector.csi.frame import N_LLTF, CsiFrame
from collector.csi.layout import decode_lltf, raw_kind
from collector.csi.parse import ParseStats, parse_stream
from collector.recording import META_NAME, RunWriter
from localization.import_grid import (
    DECIMALS,
    QUANTUM,
    ImporterError,
    pose_labels,
    position_key,
    sensors_meta,
    synthesize_grid,
    targets_by_position,
)
from localization.rebuild import read_point, rebuild, recover

log = logging.getLogger(__name__)

DEFAULT_RATE_HZ = 50.0
MANIFEST_COLUMNS = ("file", "sensor", "x", "y", "z", "session")
_KEPT = ("seq", "timestamp", "rssi", "noise_floor", "agc_gain", "fft_gain", "channel", "secondary_channel", "cwb",
         "first_word_invalid", "rate", "sig_mode", "mcs", "compensated", "fmt", "mac", "host_time", "wall_clock")
_NO_CSI = np.full(N_LLTF, np.nan, np.complex64)  # a recording stores the raw bytes; frames here carry no csi
_NO_CSI.flags.writeable = False


@dataclass
class Entry:
    """One manifest row: a log file, its sensor and the drone's position while it was recorded."""

    file: Path
    sensor: int
    position: tuple[float, float, float]
    session: int


def rate_from_timestamps(timestamps: np.ndarray) -> float | None:
    """Mean frame rate (Hz) if the timestamps look like a non-decreasing microsecond clock, else None."""
    t = np.asarray(timestamps, dtype=np.float64)
    if len(t) < 2 or (np.diff(t) < 0).any() or t[-1] <= t[0]:
        return None
    rate = (len(t) - 1) * 1e6 / (t[-1] - t[0])
    return float(rate) if 1.0 <= rate <= 1000.0 else None


def check_sensor(sensor: object, source: str) -> int:
    if isinstance(sensor, bool) or not isinstance(sensor, int) or not 1 <= sensor <= 255:
        raise ImporterError(f"{source}: sensor id must be an integer 1..255 (got {sensor!r})")
    return sensor


def check_position(position: Sequence[float], source: str) -> tuple[float, float, float]:
    p = tuple(float(v) for v in position)
    if len(p) != 3 or not all(math.isfinite(v) for v in p):
        raise ImporterError(f"{source}: position must be 3 finite numbers X,Y,Z in metres (got {position!r})")
    if p[0] < 0 or p[1] < 0 or p[2] <= 0 or max(map(abs, p)) > 1000:
        raise ImporterError(f"{source}: position {list(p)} outside the room frame (origin at a floor corner: "
                            "0 <= x, y and 0 < z, metres, within 1 km)")
    return p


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


@dataclass
class SensorLog:
    """One log file read: per frame the fields a recording keeps, and the raw bytes to store."""

    path: Path
    sensor: int
    cols: dict[str, np.ndarray]
    raw: list[np.ndarray]
    rebuilt: int  # frames whose raw bytes were rebuilt from the parsed CSI
    stats: ParseStats

    def __len__(self) -> int:
        return len(self.raw)

    @property
    def wall_clock(self) -> bool:
        return bool(len(self) and self.cols["wall_clock"].all())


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
    rebuilt = np.empty((len(batch), 2 * N_LLTF), np.int8)
    rebuilt[:, 0::2], rebuilt[:, 1::2] = csi.imag.astype(np.int8), csi.real.astype(np.int8)
    raws = [batch.raw[i, :lengths[i]].copy() if ok[i] else rebuilt[i].copy() for i in range(len(batch))]
    return raws, int((~ok).sum())


def read_log(path: Path, sensor: int) -> SensorLog:
    """Parse one log file block by block; an ImporterError names the file when nothing in it is usable."""
    path = Path(path)
    stats, parts, raws, rebuilt = ParseStats(), [], [], 0
    try:
        with open(path, "rb") as f:
            for batch, st in parse_stream(f, sensor_id=sensor):
                stats.add(st)
                if len(batch):
                    r, n = _recordable(batch)
                    raws += r
                    rebuilt += n
                    parts.append({k: getattr(batch, k) for k in _KEPT})
    except FileNotFoundError:
        raise ImporterError(f"{path}: file not found") from None
    except OSError as e:
        raise ImporterError(f"{path}: cannot read: {e}") from None
    if not raws:
        counts = ", ".join(f"{f.name} {getattr(stats, f.name)}" for f in fields(stats)
                           if isinstance(getattr(stats, f.name), int) and getattr(stats, f.name))
        first = f"; first: {stats.first_problem}" if stats.first_problem else ""
        raise ImporterError(f"{path}: no usable CSI lines ({counts or 'empty file'}){first}")
    cols = {k: np.concatenate([p[k] for p in parts]) for k in _KEPT}
    return SensorLog(path, sensor, cols, raws, rebuilt, stats)


def _frames(slog: SensorLog, host_time: np.ndarray) -> list[CsiFrame]:
    c = {k: v.tolist() for k, v in slog.cols.items()}
    sid = slog.sensor
    gain = lambda v: None if v != v else int(v)  # noqa: E731  (NaN: the format has no gains)
    return [CsiFrame(sensor_id=sid, seq=c["seq"][i], host_time=t, timestamp=c["timestamp"][i], rssi=c["rssi"][i],
                     noise_floor=c["noise_floor"][i], agc_gain=gain(c["agc_gain"][i]), fft_gain=gain(c["fft_gain"][i]),
                     channel=c["channel"][i], secondary_channel=c["secondary_channel"][i], cwb=c["cwb"][i],
                     first_word_invalid=c["first_word_invalid"][i], csi=_NO_CSI, raw=slog.raw[i], fmt=c["fmt"][i],
                     compensated=c["compensated"][i], mac=c["mac"][i], rate=c["rate"][i], sig_mode=c["sig_mode"][i],
                     mcs=c["mcs"][i])
            for i, t in enumerate(host_time.tolist())]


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


def import_session(entries: Iterable[Entry], out: Path, rate_hz: float | None = None,
                   progress: bool = False) -> Path:
    """Every entry's log into run `out` (created or extended): one capture per position, written once."""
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
    first = [read_log(e.file, e.sensor) for e in by_point[keys[0]]]  # also fixes the grid's rate and channel
    first_rate = rate_hz or rate_from_timestamps(first[0].cols["timestamp"]) or DEFAULT_RATE_HZ
    channel = int(np.bincount(np.concatenate([s.cols["channel"] for s in first])).argmax())
    writer = _open_or_create(out, keys, {e.sensor for e in entries}, sessions[0], first_rate,
                             max(len(s) for s in first), channel, str(entries[0].file))
    importer = writer.meta.get("importer", {})
    by_pos = targets_by_position(writer.grid)
    all_sensors = {s.id for s in writer.grid.room.sensors}
    bar = tqdm(total=len(keys), unit="position", desc=f"import {out.name}", disable=not progress, leave=False)
    with bar:
        for k, key in enumerate(keys):
            logs = first if k == 0 else [read_log(e.file, e.sensor) for e in by_point[key]]
            _write_point(writer, by_pos[key], key, logs, rate_hz, importer, all_sensors, out)
            bar.update(1)
    writer.update(importer=importer)
    writer.set_status("complete", importer="esp-csi")
    return out


def _write_point(writer: RunWriter, target, key: tuple[int, int, int], logs: list[SensorLog],
                 rate_hz: float | None, importer: dict, all_sensors: set[int], out: Path) -> None:
    file_rate = rate_hz or rate_from_timestamps(logs[0].cols["timestamp"])
    point = importer.setdefault("points", {}).setdefault(_point_key(key), {"rate_hz": file_rate or DEFAULT_RATE_HZ})
    rate = float(point["rate_hz"])
    frames, pose = ([], np.zeros((0, 3)))
    if target.point_id in writer.done_points():
        frames, pose = read_point(out, target.point_id)
    xyz = np.round(np.array(key, dtype=np.float64) * QUANTUM, DECIMALS)
    for slog in logs:
        start = sum(f.sensor_id == slog.sensor for f in frames)
        host = slog.cols["host_time"] if slog.wall_clock else (start + np.arange(len(slog))) / rate
        frames += _frames(slog, host)
        pose = np.vstack([pose, np.tile(xyz, (len(slog), 1))])
        st = slog.stats
        report = {"file": str(slog.path), "sensor": slog.sensor, "position": xyz.round(4).tolist(),
                  "point_id": target.point_id, "frames": len(slog), "raw_rebuilt": slog.rebuilt,
                  "clock": "wall clock" if slog.wall_clock else "index / rate",
                  "file_rate_hz": rate_from_timestamps(slog.cols["timestamp"]), "rate_hz_used": rate,
                  "stats": {f.name: getattr(st, f.name) for f in fields(st) if getattr(st, f.name)}
                  | {"parsed": st.parsed, "skipped": st.skipped}}
        importer.setdefault("imports", []).append(report)
        log.debug("imported %s: %s", slog.path, report)
    present = {f.sensor_id for f in frames}
    writer.write_capture(target, frames, pose_labels(pose), missing_sensors=sorted(all_sensors - present))


def import_esp_csi(files: list[Path], position: tuple[float, float, float], out: Path, sensor: int | None = None,
                   session: int = 0, rate_hz: float | None = None) -> Path:
    """Raw CSI logs (one sensor each, at `position`) -> frames of that point in run `out` (created or extended).

    Sensor id per file: `sensor`, else 1, 2, 3... in file order. Per-file ParseStats are kept in meta
    `importer.imports`.
    """
    if not files:
        raise ImporterError("import_esp_csi: no files given")
    pos = check_position(position, "--position")
    ids = [check_sensor(sensor, "--sensor") if sensor is not None else i + 1 for i in range(len(files))]
    return import_session([Entry(Path(f), s, pos, session) for f, s in zip(files, ids, strict=True)], out, rate_hz)
