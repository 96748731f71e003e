"""One parser for the four ESP CSI line formats (REFERENCE.md section 2); the writer back is `write.py`.

Two paths share the column tables (`columns.py`) and the subcarrier layout:
- `parse_line`: one line (one UDP datagram) -> `CsiFrame` or None. Well-formed esp-radar lines (what our
  sensors send) take a fast path (`radar_fast.py`) that gives the same frame; anything else comes here.
- `parse_lines`: many lines -> columnar `CsiBatch`. Lines are classified in one cheap Python pass, then parsed
  in chunks with pyarrow (metadata columns) and `np.fromstring` (the int8 data); a chunk that fails any check
  is re-parsed line by line with the `parse_line` core, so bad lines are counted exactly and never crash.

A line is identified by itself: the number of columns before the data and whether the data is quoted.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from collector.csi import layout
from collector.csi.columns import (
    COLUMNS,
    DEFAULTS,
    FLOAT_COLUMNS,
    FRAME_COLUMNS,
    HEADERS,
    INT_FIELDS,
    STRING_COLUMNS,
    ParseOptions,
    check_format,
)
from collector.csi.columns import header as header  # re-exported: the tables moved to columns.py
from collector.csi.frame import CSI_TOOL, ESP_CSI_C6, ESP_RADAR, FORMATS, N_LLTF, CsiFrame
from collector.csi.radar_fast import parse_radar
from collector.csi.write import format_line as format_line  # re-exported: the writer moved to write.py

MAX_LINE_CHARS = 8192  # the longest real line (HT40 STBC, 612 values) is about 3,500 characters
CHUNK_LINES = 16384

# (number of columns before the data, data quoted) -> format
_BY_SHAPE = {(len(c), f != CSI_TOOL): f for f, c in COLUMNS.items()}
_HEADER_SHAPE = {len(h.split(",")): f for f, h in HEADERS.items()}

TRUNCATED, GARBAGE = "truncated", "garbage"
_DEFAULT_OPTIONS = ParseOptions()  # read only


@dataclass
class ParseStats:
    parsed: int = 0
    not_csi: int = 0  # other text (log lines, headers)
    headers: int = 0  # of which header lines
    truncated: int = 0
    garbage: int = 0
    oversized: int = 0
    non_utf8: int = 0

    @property
    def skipped(self) -> int:
        return self.not_csi + self.truncated + self.garbage + self.oversized + self.non_utf8


def detect_format(line: str | bytes) -> str | None:
    """The format named by a header line or shown by a CSI line; None for anything else."""
    if isinstance(line, bytes | bytearray):
        line = line.decode("utf-8", "replace")
    line = line.strip()
    if line.startswith("type,"):
        fmt = _HEADER_SHAPE.get(line.count(",") + 1)
        last = line.rsplit(",", 1)[-1]
        return fmt if last == ("CSI_DATA" if fmt == CSI_TOOL else "data") else None
    if not line.startswith("CSI_DATA"):
        return None
    head, _, _ = line.partition("[")
    return _BY_SHAPE.get((head.count(","), head.endswith('"')))


# --------------------------------------------------------------------------------------------- layout


def _lltf_pairs(fmt: str, secondary_channel: int, opts: ParseOptions) -> tuple[np.ndarray, int, np.ndarray]:
    """(entry index of each LLTF subcarrier in the printed data, values needed, first-word mask)."""
    chip = layout.ESP32C6 if fmt == ESP_CSI_C6 else layout.ESP32
    mask = layout.first_word_mask(secondary_channel, chip)
    if fmt == ESP_RADAR:
        return layout.filtered_order(opts.reversed_radar), 2 * N_LLTF, mask
    return layout.lltf_entries(secondary_channel, chip), layout.LLTF_BUFFER_BYTES[chip], mask


def _lltf(values: np.ndarray, entries: np.ndarray, invalid: np.ndarray | None) -> np.ndarray:
    """I + jQ from printed (imag, real) pairs; values (..., n) -> complex64 (..., 52)."""
    order = np.empty(2 * entries.size, np.int64)
    order[0::2], order[1::2] = 2 * entries + 1, 2 * entries  # real first: a float32 pair viewed as complex64
    csi = np.ascontiguousarray(values[..., order], dtype=np.float32).view(np.complex64)
    if invalid is not None:
        csi[..., invalid] = complex(np.nan, np.nan)
    return csi


# --------------------------------------------------------------------------------------------- one line


def _split(line: str, fmt: str | None) -> tuple[str, list[str], str] | str:
    """(format, metadata fields, data body) or a failure reason."""
    head, bracket, data = line.partition("[")
    if not bracket:
        return TRUNCATED
    quoted = head.endswith('"')
    fields = head.split(",")[:-1]
    detected = _BY_SHAPE.get((len(fields), quoted))
    if detected is None or (fmt is not None and detected != fmt):
        return GARBAGE
    end = ']"' if quoted else "]"
    if not data.endswith(end):
        return TRUNCATED
    return detected, fields, data[: -len(end)]


def _parse_one(line: str, fmt: str | None, sensor_id: int, host_time: float, opts: ParseOptions) -> CsiFrame | str:
    if len(line) > MAX_LINE_CHARS:
        return "oversized"
    line = line.strip()
    if not line.startswith("CSI_DATA"):
        return "not_csi"
    split = _split(line, fmt)
    if isinstance(split, str):
        return split
    fmt, fields, body = split
    try:
        tokens = body.split() if fmt == CSI_TOOL else body.split(",")
        values = np.array([int(t) for t in tokens], dtype=np.int64)
        cols = {}
        for name, text in zip(COLUMNS[fmt], fields, strict=True):
            cols[name] = text if name in STRING_COLUMNS else float(text) if name in FLOAT_COLUMNS else int(text)
        secondary = int(cols.get("secondary_channel", 0))
        entries, need, mask = _lltf_pairs(fmt, secondary, opts)
    except ValueError:
        return GARBAGE
    if values.size and (values.min() < -128 or values.max() > 127):
        return GARBAGE
    if values.size < need:
        return TRUNCATED
    fwi = bool(cols["first_word_invalid"]) if "first_word_invalid" in cols else opts.csi_tool_first_word_invalid
    extra = {k: v for k, v in cols.items() if k not in FRAME_COLUMNS}
    return CsiFrame(
        sensor_id=sensor_id, host_time=host_time, **{k: int(cols.get(k, DEFAULTS.get(k, 0))) for k in INT_FIELDS},
        agc_gain=int(cols["agc_gain"]) if "agc_gain" in cols else None,
        fft_gain=int(cols["fft_gain"]) if "fft_gain" in cols else None,
        first_word_invalid=fwi, csi=_lltf(values, entries, mask if fwi else None), raw=values.astype(np.int8),
        fmt=fmt, compensated=opts.compensated, mac=cols["mac"], extra=extra,
    )


def try_parse_line(
    line: str | bytes, fmt: str | None = None, sensor_id: int = 0, host_time: float = 0.0,
    options: ParseOptions | None = None,
) -> CsiFrame | str:
    """Like `parse_line`, but says why a line was skipped: a ParseStats field name ("not_csi", "garbage", ...)."""
    if fmt is not None:
        check_format(fmt)
    opts = options or _DEFAULT_OPTIONS
    if fmt is None or fmt == ESP_RADAR:
        frame = parse_radar(line, MAX_LINE_CHARS, sensor_id, host_time, opts)
        if frame is not None:
            return frame
    if isinstance(line, bytes | bytearray | memoryview):
        try:
            line = bytes(line).decode("utf-8")
        except UnicodeDecodeError:
            return "non_utf8"
    return _parse_one(line, fmt, sensor_id, host_time, opts)


def parse_line(
    line: str | bytes, fmt: str | None = None, sensor_id: int = 0, host_time: float = 0.0,
    options: ParseOptions | None = None,
) -> CsiFrame | None:
    """One CSI line (or UDP datagram) -> CsiFrame; None when it is not a valid CSI line."""
    if fmt is None or fmt == ESP_RADAR:  # the common case first, without the wrapper's checks
        frame = parse_radar(line, MAX_LINE_CHARS, sensor_id, host_time, options or _DEFAULT_OPTIONS)
        if frame is not None:
            return frame
    result = try_parse_line(line, fmt, sensor_id, host_time, options)
    return None if isinstance(result, str) else result


# --------------------------------------------------------------------------------------------- batch

_BATCH_INT = ("sensor_id",) + INT_FIELDS


@dataclass
class CsiBatch:
    """Columnar frames: one entry per frame, CsiFrame's field names; gains float with NaN for missing."""

    sensor_id: np.ndarray
    seq: np.ndarray
    host_time: np.ndarray
    timestamp: np.ndarray
    rssi: np.ndarray
    noise_floor: np.ndarray
    agc_gain: np.ndarray
    fft_gain: np.ndarray
    channel: np.ndarray
    secondary_channel: np.ndarray
    cwb: np.ndarray
    first_word_invalid: np.ndarray
    csi: np.ndarray  # complex64 (N, 52)
    raw: np.ndarray  # int8 (N, max raw length), zero padded
    raw_len: np.ndarray  # values printed per frame
    fmt: np.ndarray
    compensated: np.ndarray
    mac: np.ndarray
    rate: np.ndarray
    sig_mode: np.ndarray
    mcs: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # other columns (float NaN / None where absent)

    def __len__(self) -> int:
        return len(self.seq)

    @property
    def amplitude(self) -> np.ndarray:
        return np.abs(self.csi)

    def __getitem__(self, i: int) -> CsiFrame:
        extra = {}
        for k, col in self.extra.items():
            v = col[i]
            if v is None or (isinstance(v, float) and np.isnan(v)):
                continue
            v = v.item() if isinstance(v, np.generic) else v
            extra[k] = int(v) if isinstance(v, float) and v.is_integer() and k not in FLOAT_COLUMNS else v
        gain = {k: None if np.isnan(v := getattr(self, k)[i]) else int(v) for k in ("agc_gain", "fft_gain")}
        return CsiFrame(
            **{k: int(getattr(self, k)[i]) for k in _BATCH_INT}, **gain, host_time=float(self.host_time[i]),
            first_word_invalid=bool(self.first_word_invalid[i]), csi=self.csi[i].copy(),
            raw=self.raw[i, : self.raw_len[i]].copy(), fmt=str(self.fmt[i]), compensated=bool(self.compensated[i]),
            mac=str(self.mac[i]), extra=extra,
        )

    def frames(self) -> Iterable[CsiFrame]:
        return (self[i] for i in range(len(self)))


def _batch_from_frames(frames: list[CsiFrame]) -> dict:
    n = len(frames)
    width = max((f.raw.size for f in frames), default=0)
    raw = np.zeros((n, width), np.int8)
    for i, f in enumerate(frames):
        raw[i, : f.raw.size] = f.raw
    cols = {k: np.array([getattr(f, k) for f in frames], np.int64).reshape(n) for k in _BATCH_INT}
    for k in ("agc_gain", "fft_gain"):
        cols[k] = np.array([np.nan if getattr(f, k) is None else getattr(f, k) for f in frames], np.float64)
    cols["host_time"] = np.array([f.host_time for f in frames], np.float64).reshape(n)
    cols["first_word_invalid"] = np.array([f.first_word_invalid for f in frames], bool).reshape(n)
    cols["compensated"] = np.array([f.compensated for f in frames], bool).reshape(n)
    cols["csi"] = np.array([f.csi for f in frames], np.complex64).reshape(n, N_LLTF)
    cols["raw"], cols["raw_len"] = raw, np.array([f.raw.size for f in frames], np.int64).reshape(n)
    cols["fmt"] = np.array([f.fmt for f in frames], object).reshape(n)
    cols["mac"] = np.array([f.mac for f in frames], object).reshape(n)
    keys = {k for f in frames for k in f.extra}
    cols["extra"] = {k: _extra_column([f.extra.get(k) for f in frames], k) for k in keys}
    return cols


def _extra_column(values: list, key: str) -> np.ndarray:
    if key in STRING_COLUMNS:
        return np.array(values, dtype=object)
    return np.array([np.nan if v is None else v for v in values], dtype=np.float64)


_DICT = pa.dictionary(pa.int32(), pa.string())  # few distinct MACs: no Python string per row
_ARROW_TYPES = {
    f: {c: _DICT if c in STRING_COLUMNS else pa.float64() if c in FLOAT_COLUMNS else pa.int64() for c in cols}
    | {"data": pa.string()}
    for f, cols in COLUMNS.items()
}
_MARK = 1000  # not an int8: ends each line's values in the joined data text


def _read_table(fmt: str, text: bytes, n: int) -> tuple[dict[str, np.ndarray], np.ndarray] | None:
    """Columns and the marker-delimited int64 data values of n well-formed lines of one format, else None."""
    names = COLUMNS[fmt]
    try:
        table = pacsv.read_csv(
            io.BytesIO(text),
            read_options=pacsv.ReadOptions(column_names=[*names, "data"]),
            parse_options=pacsv.ParseOptions(quote_char='"' if fmt != CSI_TOOL else False),
            convert_options=pacsv.ConvertOptions(
                column_types=_ARROW_TYPES[fmt], null_values=[], strings_can_be_null=False,
            ),
        )
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return None
    if table.num_rows != n or table.column("type").combine_chunks().dictionary.to_pylist() != ["CSI_DATA"]:
        return None  # blank lines, a line broken in two, or text that is not a CSI line
    # The string column's value buffer holds every "[...]" back to back: one np.fromstring reads them all.
    data = table.column("data").combine_chunks()
    offsets = np.frombuffer(data.buffers()[1], np.int32, n + 1, data.offset * 4)
    if np.diff(offsets).max() > MAX_LINE_CHARS - 1024:  # near the limit: the line-by-line path decides
        return None
    blob = data.buffers()[2].to_pybytes()[offsets[0]: offsets[-1]]
    if blob.count(b"[") != n or blob.count(b"]") != n or blob[:1] != b"[":
        return None
    sep = " " if fmt == CSI_TOOL else ","
    try:
        values = np.fromstring(blob.replace(b"[", b" ").replace(b"]", f"{sep}{_MARK}{sep}".encode()), np.int64, sep=sep)
    except ValueError:
        return None
    return {name: _to_numpy(table.column(name)) for name in names if name != "type"}, values


def _to_numpy(column: pa.ChunkedArray) -> np.ndarray:
    if pa.types.is_dictionary(column.type):
        column = column.combine_chunks()
        return column.dictionary.to_numpy(zero_copy_only=False).astype(object)[column.indices.to_numpy()]
    return column.to_numpy()


def _parse_chunk(fmt: str, text: bytes, n: int, sensor_id: int, opts: ParseOptions) -> dict | None:
    """Vectorised parse of n lines of one format; None when any check fails (then: line by line)."""
    read = _read_table(fmt, text, n)
    if read is None:
        return None
    cols, values = read
    marks = np.flatnonzero(values > 127)
    if marks.size != n or (values[marks] != _MARK).any() or values.min() < -128:
        return None
    counts = np.diff(marks, prepend=-1) - 1
    width = int(counts.max())
    if (counts == width).all():
        raw = values.reshape(n, width + 1)[:, :width].astype(np.int8)
    else:
        raw = np.zeros((n, width), np.int8)
        raw[np.arange(width) < counts[:, None]] = values[values != _MARK]
    secondary = cols.get("secondary_channel", np.zeros(n, np.int64))
    if not np.isin(secondary, (0, 1, 2)).all():
        return None
    if "first_word_invalid" in cols:
        fwi = cols["first_word_invalid"] != 0
    else:
        fwi = np.full(n, opts.csi_tool_first_word_invalid)
    csi = np.empty((n, N_LLTF), np.complex64)
    for rows in (secondary == 0, secondary != 0):
        if not rows.any():
            continue
        entries, need, mask = _lltf_pairs(fmt, int(secondary[rows][0]), opts)
        if counts[rows].min() < need:
            return None
        part = _lltf(raw[rows], entries, None)
        part[np.ix_(fwi[rows], mask)] = complex(np.nan, np.nan)
        csi[rows] = part
    out = {k: cols[k] if k in cols else np.full(n, DEFAULTS.get(k, 0), np.int64) for k in INT_FIELDS}
    for k in ("agc_gain", "fft_gain"):
        out[k] = cols[k].astype(np.float64) if k in cols else np.full(n, np.nan)
    out.update(
        sensor_id=np.full(n, sensor_id, np.int64), host_time=np.zeros(n), first_word_invalid=fwi,
        compensated=np.full(n, opts.compensated), csi=csi, raw=raw, raw_len=counts,
        fmt=np.full(n, fmt, dtype=object), mac=cols["mac"].astype(object),
    )
    out["extra"] = {
        k: v.astype(object) if k in STRING_COLUMNS else v.astype(np.float64)
        for k, v in cols.items() if k not in FRAME_COLUMNS
    }
    return out


def _concat(parts: list[tuple[np.ndarray, dict]]) -> CsiBatch:
    if not parts:
        return CsiBatch(**_batch_from_frames([]))
    order = np.concatenate([o for o, _ in parts])
    width = max(c["raw"].shape[1] for _, c in parts)
    merged = {}
    for key in parts[0][1]:
        if key == "extra":
            continue
        arrays = [c[key] for _, c in parts]
        if key == "raw" and any(a.shape[1] != width for a in arrays):
            arrays = [np.pad(a, ((0, 0), (0, width - a.shape[1]))) for a in arrays]
        merged[key] = np.concatenate(arrays)
    keys = sorted({k for _, c in parts for k in c["extra"]})
    merged["extra"] = {}
    for k in keys:
        fill = None if k in STRING_COLUMNS else np.nan
        merged["extra"][k] = np.concatenate([
            c["extra"][k] if k in c["extra"] else np.full(len(o), fill, dtype=object if fill is None else np.float64)
            for o, c in parts
        ])
    if len(parts) > 1 and (np.diff(order) < 0).any():
        idx = np.argsort(order, kind="stable")
        merged = {k: v[idx] for k, v in merged.items() if k != "extra"} | {
            "extra": {k: v[idx] for k, v in merged["extra"].items()}
        }
    return CsiBatch(**merged)


def _clean_chunk(chunk: list, fmt: str | None) -> tuple[str, bytes] | None:
    """(format of the first line, joined text): a guess that every line is a CSI line of that format."""
    first = chunk[0]
    try:
        if isinstance(first, str):
            text = "".join(chunk) if first.endswith("\n") else "\n".join(chunk)
        else:
            text = (b"".join(chunk) if first.endswith(b"\n") else b"\n".join(chunk)).decode("utf-8")
    except (TypeError, UnicodeDecodeError):
        return None
    detected = detect_format(chunk[0])
    if detected is None or (fmt is not None and detected != fmt):
        return None
    return detected, text.encode()  # _read_table checks every row (count, type, length)


def _parse_lines_chunk(chunk: list, start: int, fmt: str | None, sensor_id: int, opts: ParseOptions,
                       stats: ParseStats, parts: list) -> None:
    if not chunk:
        return
    clean = _clean_chunk(chunk, fmt)
    if clean is not None:
        cols = _parse_chunk(clean[0], clean[1], len(chunk), sensor_id, opts)
        if cols is not None:
            parts.append((np.arange(start, start + len(chunk)), cols))
            stats.parsed += len(chunk)
            return
    groups: dict[str, tuple[list[int], list[str]]] = {f: ([], []) for f in FORMATS}
    shape = _BY_SHAPE
    for i, line in enumerate(chunk, start):
        if not isinstance(line, str):
            try:
                line = bytes(line).decode("utf-8")
            except UnicodeDecodeError:
                stats.non_utf8 += 1
                continue
        if len(line) > MAX_LINE_CHARS:
            stats.oversized += 1
            continue
        line = line.strip()
        if not line.startswith("CSI_DATA"):
            stats.not_csi += 1
            stats.headers += line.startswith("type,")
            continue
        head, bracket, data = line.partition("[")
        if not bracket:
            stats.truncated += 1
            continue
        quoted = head[-1:] == '"'
        f = shape.get((head.count(","), quoted))
        if f is None or (fmt is not None and f != fmt):
            stats.garbage += 1
            continue
        if not data.endswith(']"' if quoted else "]"):
            stats.truncated += 1
            continue
        groups[f][0].append(i)
        groups[f][1].append(line)
    for f, (order, group) in groups.items():
        if not group:
            continue
        cols = _parse_chunk(f, "\n".join(group).encode(), len(group), sensor_id, opts)
        if cols is not None:
            parts.append((np.asarray(order), cols))
            stats.parsed += len(group)
            continue
        frames, kept = [], []
        for j, line in zip(order, group, strict=True):
            result = _parse_one(line, f, sensor_id, 0.0, opts)
            if isinstance(result, str):
                setattr(stats, result, getattr(stats, result) + 1)
            else:
                frames.append(result)
                kept.append(j)
        if frames:
            parts.append((np.asarray(kept), _batch_from_frames(frames)))
            stats.parsed += len(frames)


def parse_lines(
    lines: Iterable[str | bytes] | str | bytes, fmt: str | None = None, sensor_id: int = 0,
    options: ParseOptions | None = None, threads: int | None = None,
) -> tuple[CsiBatch, ParseStats]:
    """Many lines -> (CsiBatch in input order, ParseStats). Non-CSI and bad lines are counted and skipped.

    `threads`: chunks of CHUNK_LINES lines parse in this many threads (np.fromstring and pyarrow release the
    GIL); default 1, as the gain is unmeasured on a shared machine.
    """
    if fmt is not None:
        check_format(fmt)
    opts = options or ParseOptions()
    if isinstance(lines, str):
        lines = lines.splitlines()
    elif isinstance(lines, bytes | bytearray):
        lines = bytes(lines).split(b"\n")
    jobs: list[tuple[list, int]] = []
    chunk: list = []
    start = 0
    for line in lines:
        chunk.append(line)
        if len(chunk) == CHUNK_LINES:
            jobs.append((chunk, start))
            start += len(chunk)
            chunk = []
    if chunk:
        jobs.append((chunk, start))

    def job(args: tuple[list, int]) -> tuple[ParseStats, list]:
        stats, parts = ParseStats(), []
        _parse_lines_chunk(args[0], args[1], fmt, sensor_id, opts, stats, parts)
        return stats, parts

    workers = min(threads or 1, len(jobs), os.cpu_count() or 1)
    if workers > 1:
        with ThreadPoolExecutor(workers) as pool:
            results = list(pool.map(job, jobs))
    else:
        results = [job(j) for j in jobs]
    stats, parts = ParseStats(), []
    for st, pt in results:
        for f in fields(ParseStats):
            setattr(stats, f.name, getattr(stats, f.name) + getattr(st, f.name))
        parts += pt
    return _concat(parts), stats
