"""Many CSI lines -> one columnar `CsiBatch`, with numpy and pyarrow doing the per-line work.

Input comes in blocks (a few MB of text, or CHUNK_LINES lines). A block is first read whole as if every line
were a well-formed CSI line of one format: pyarrow reads the header columns, `values.py` the int8 data, and
numpy checks every header value against what the chip can print (`limits.py`; an out-of-range row is dropped
and counted, the rest of the block is kept). A block that fails any other check (log text, a header line, a
cut line, glued text, base64 data, mixed formats) is sorted line by line in one cheap Python pass, each
format's lines are read together the same way, and whatever still fails is parsed line by line with
`line.parse_one`, so every bad line is counted exactly and nothing crashes.

`parse_stream` reads a file block by block: memory stays bounded by the block, not the file.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import BinaryIO

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from collector.csi.batch import CsiBatch, columns_from_frames, concat
from collector.csi.blocks import BLOCK_BYTES, count_lines, list_blocks, stream_blocks, text_blocks
from collector.csi.columns import (
    COLUMNS,
    DEFAULTS,
    FLOAT_COLUMNS,
    FRAME_COLUMNS,
    INT_FIELDS,
    STRING_COLUMNS,
    WALL_CLOCK_COLUMN,
    ParseOptions,
    check_format,
)
from collector.csi.frame import CSI_TOOL, ESP_RADAR, FORMATS, N_LLTF
from collector.csi.limits import bounds
from collector.csi.line import BY_SHAPE, MARK, MAX_LINE_CHARS, detect_format, parse_one
from collector.csi.printed import PendingCsi, lltf_csi, lltf_pairs
from collector.csi.stats import OUT_OF_RANGE, ParseStats, Rejected
from collector.csi.values import read_values

_DICT = pa.dictionary(pa.int32(), pa.string())  # few distinct MACs: no Python string per row


def _arrow_type(fmt: str, name: str) -> pa.DataType:
    if name in STRING_COLUMNS:
        return _DICT
    if name in FLOAT_COLUMNS or (fmt == ESP_RADAR and name == WALL_CLOCK_COLUMN):
        return pa.string()  # an integer, or the desktop tool's wall-clock text: decided per block
    return pa.int64()


_ARROW_TYPES = {f: {c: _arrow_type(f, c) for c in cols} | {"data": pa.string()} for f, cols in COLUMNS.items()}


def _numbers(column: pa.ChunkedArray, name: str) -> tuple[np.ndarray, np.ndarray | None] | None:
    """(values, wall-clock seconds or None) of a text column: integers, floats, or wall-clock text; else None."""
    try:
        if name in FLOAT_COLUMNS:
            return pc.cast(column, pa.float64()).to_numpy(), None
        return pc.cast(column, pa.int64()).to_numpy(), None
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        pass
    if name != WALL_CLOCK_COLUMN:
        return None
    try:
        ms = pc.cast(pc.cast(column, pa.timestamp("ms")), pa.int64()).to_numpy()
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None
    return np.zeros(len(ms), np.int64), ms / 1000.0


def _read_table(fmt: str, text: bytes, n: int) -> tuple[dict, np.ndarray | None, pa.ChunkedArray] | None:
    """Header columns, wall clock (or None) and the data column of n well-formed lines of one format, else None."""
    try:
        table = pacsv.read_csv(
            io.BytesIO(text),
            read_options=pacsv.ReadOptions(column_names=[*COLUMNS[fmt], "data"], use_threads=False),
            parse_options=pacsv.ParseOptions(quote_char='"' if fmt != CSI_TOOL else False),
            convert_options=pacsv.ConvertOptions(column_types=_ARROW_TYPES[fmt], null_values=[],
                                                 strings_can_be_null=False),
        )
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return None
    if table.num_rows != n or table.column("type").combine_chunks().dictionary.to_pylist() != ["CSI_DATA"]:
        return None  # blank lines, a line broken in two, or text that is not a CSI line
    cols, wall = {}, None
    for name in COLUMNS[fmt]:
        if name == "type":
            continue
        column = table.column(name)
        if pa.types.is_dictionary(column.type):
            column = column.combine_chunks()
            cols[name] = column.dictionary.to_numpy(zero_copy_only=False).astype(object)[column.indices.to_numpy()]
        elif pa.types.is_string(column.type):
            read = _numbers(column, name)
            if read is None:
                return None
            cols[name], w = read
            wall = w if w is not None else wall
            if w is not None:
                cols.pop(name)
        else:
            cols[name] = column.to_numpy()
    return cols, wall, table.column("data")


def _range_check(fmt: str, cols: dict, rows: np.ndarray, stats: ParseStats) -> np.ndarray | None:
    """Rows whose header values all fit (bool); the rest counted per first offending field. None: all fit."""
    names = [c for c in COLUMNS[fmt] if c in cols and cols[c].dtype.kind == "i"]
    lo, hi = bounds(names, fmt)
    bad = None
    for k, name in enumerate(names):
        out = (cols[name] < lo[k]) | (cols[name] > hi[k])
        if out.any():
            first = np.flatnonzero(out & (True if bad is None else ~bad))
            for r in first:
                stats.count(Rejected(OUT_OF_RANGE, name, int(cols[name][r])), int(rows[r]) + 1)
            bad = out if bad is None else bad | out
    return None if bad is None else ~bad


def _parse_chunk(fmt: str, text: bytes, rows: np.ndarray, sensor_id: int, opts: ParseOptions,
                 stats: ParseStats) -> dict | None:
    """Columns of the lines `rows` (input line indices) in `text`, one format; None when a check fails."""
    n = len(rows)
    read = _read_table(fmt, text, n)
    if read is None:
        return None
    cols, wall, data = read
    values = read_values(data, " " if fmt == CSI_TOOL else ",", MAX_LINE_CHARS - 1024)
    if values is None:
        return None
    raw, counts = values
    secondary = cols.get("secondary_channel", np.zeros(n, np.int64))
    checked = ParseStats()
    keep = _range_check(fmt, cols, rows, checked)
    fits = secondary if keep is None else secondary[keep]
    if not np.isin(fits, (0, 1, 2)).all():
        return None
    if "first_word_invalid" in cols:
        fwi = cols["first_word_invalid"] != 0
    else:
        fwi = np.full(n, opts.csi_tool_first_word_invalid)
    csi = _lltf_rows(fmt, raw, counts, secondary, fwi, keep, opts)
    if csi is None:
        return None
    stats.add(checked)
    out = {k: cols[k] if k in cols else np.full(n, DEFAULTS.get(k, 0), np.int64) for k in INT_FIELDS}
    for k in ("agc_gain", "fft_gain"):
        out[k] = cols[k].astype(np.float64) if k in cols else np.full(n, np.nan)
    out.update(
        sensor_id=np.full(n, sensor_id, np.int64), host_time=np.zeros(n) if wall is None else wall,
        first_word_invalid=fwi, compensated=np.full(n, opts.compensated), wall_clock=np.full(n, wall is not None),
        csi=csi, raw=raw, raw_len=counts, fmt=np.full(n, fmt, dtype=object), mac=cols["mac"].astype(object),
    )
    out["extra"] = {
        k: v.astype(object) if k in STRING_COLUMNS else v.astype(np.float64)
        for k, v in cols.items() if k not in FRAME_COLUMNS
    }
    if keep is not None:
        out = {k: v[keep] for k, v in out.items() if k != "extra"} | {
            "extra": {k: v[keep] for k, v in out["extra"].items()}, "_kept": keep}
    return out


def _lltf_rows(fmt: str, raw: np.ndarray, counts: np.ndarray, secondary: np.ndarray, fwi: np.ndarray,
               keep: np.ndarray | None, opts: ParseOptions) -> np.ndarray | PendingCsi | None:
    """CSI of every row (rows not kept are left unset; one layout: decoded when joined, `PendingCsi`);
    None when a row is too short for its LLTF."""
    if keep is None and (secondary == secondary[0]).all():  # the common case: one layout, no copy
        entries, need, mask = lltf_pairs(fmt, int(secondary[0]), opts)
        if counts.min() < need:
            return None
        return PendingCsi(entries, mask, fwi)
    csi = np.empty((len(raw), N_LLTF), np.complex64)
    for sel in (secondary == 0, secondary != 0):
        if keep is not None:
            sel &= keep
        if not sel.any():
            continue
        entries, need, mask = lltf_pairs(fmt, int(secondary[sel][0]), opts)
        if counts[sel].min() < need:
            return None
        part = lltf_csi(raw[sel], entries, None)
        part[np.ix_(fwi[sel], mask)] = complex(np.nan, np.nan)
        csi[sel] = part
    return csi


def _decode(line: str | bytes, stats: ParseStats, number: int) -> str | None:
    if isinstance(line, str):
        return line
    try:
        return bytes(line).decode("utf-8")
    except UnicodeDecodeError:
        stats.count("non_utf8", number)
        return None


def _line_by_line(chunk: list, start: int, fmt: str | None, sensor_id: int, opts: ParseOptions,
                  stats: ParseStats, parts: list) -> None:
    """Sort the lines by format (counting what is not a CSI line), then read each format's lines together."""
    groups: dict[str, tuple[list[int], list[str]]] = {f: ([], []) for f in FORMATS}
    singles: tuple[list[int], list[str]] = ([], [])  # base64 data: one line at a time
    for i, line in enumerate(chunk, start):
        line = _decode(line, stats, i + 1)
        if line is None:
            continue
        if len(line) > MAX_LINE_CHARS:
            stats.count("oversized", i + 1)
            continue
        line = line.strip()
        if not line.startswith(MARK):
            at = -1 if line.startswith("type,") else line.rfind(MARK + ",")
            if at < 0:
                stats.count("not_csi", i + 1)
                stats.headers += line.startswith("type,")
                continue
            line = line[at:]
            stats.glued += 1
        head, bracket, data = line.partition("[")
        if not bracket:
            singles[0].append(i)
            singles[1].append(line)
            continue
        quoted = head[-1:] == '"'
        f = BY_SHAPE.get((head.count(","), quoted))
        if f is None or (fmt is not None and f != fmt):
            stats.count("garbage", i + 1)
            continue
        if not data.endswith(']"' if quoted else "]"):
            stats.count("truncated", i + 1)
            continue
        groups[f][0].append(i)
        groups[f][1].append(line)
    for f, (order, group) in groups.items():
        if not group:
            continue
        rows = np.asarray(order)
        cols = _parse_chunk(f, "\n".join(group).encode(), rows, sensor_id, opts, stats)
        if cols is not None:
            parts.append((rows[_kept(cols, rows)], cols))
            stats.parsed += len(cols["seq"])
            continue
        _one_by_one(order, group, f, sensor_id, opts, stats, parts)
    _one_by_one(*singles, fmt, sensor_id, opts, stats, parts)


def _kept(cols: dict, rows: np.ndarray) -> np.ndarray:
    """Which of `rows` survived the range check (the columns hold only those)."""
    kept = cols.pop("_kept", None)
    return np.ones(len(rows), bool) if kept is None else kept


def _one_by_one(order: list[int], lines: list[str], fmt: str | None, sensor_id: int, opts: ParseOptions,
                stats: ParseStats, parts: list) -> None:
    frames, kept, wall = [], [], []
    for j, line in zip(order, lines, strict=True):
        result = parse_one(line, fmt, sensor_id, None, opts)
        if isinstance(result, str):
            stats.count(result, j + 1)
            continue
        frames.append(result)
        kept.append(j)
        wall.append(result.fmt == ESP_RADAR and WALL_CLOCK_COLUMN not in result.extra)
    if frames:
        parts.append((np.asarray(kept), columns_from_frames(frames, wall)))
        stats.parsed += len(frames)


def _parse_block(chunk: list | bytes, start: int, fmt: str | None, sensor_id: int, opts: ParseOptions,
                 stats: ParseStats, parts: list) -> None:
    """One block: a list of lines, or text whose every line ends with a newline."""
    if isinstance(chunk, bytes):
        first = chunk[: chunk.find(b"\n")]
        n = chunk.count(b"\n")
        text = chunk
    else:
        first, n = chunk[0], len(chunk)
        text = _joined(chunk)
    guess = detect_format(first) if first[:8] in ("CSI_DATA", b"CSI_DATA") else None
    if text is not None and guess is not None and (fmt is None or guess == fmt):
        rows = np.arange(start, start + n)
        cols = _parse_chunk(guess, text, rows, sensor_id, opts, stats)
        if cols is not None:
            parts.append((rows[_kept(cols, rows)], cols))
            stats.parsed += len(cols["seq"])
            return
    lines = chunk[:-1].split(b"\n") if isinstance(chunk, bytes) else chunk
    _line_by_line(lines, start, fmt, sensor_id, opts, stats, parts)


def _joined(chunk: list) -> bytes | None:
    try:
        if isinstance(chunk[0], str):
            return ("".join(chunk) if chunk[0].endswith("\n") else "\n".join(chunk)).encode()
        joined = b"".join(chunk) if chunk[0].endswith(b"\n") else b"\n".join(chunk)
        joined.decode("utf-8")
        return joined
    except (TypeError, UnicodeDecodeError, UnicodeEncodeError):
        return None


def _run(blocks: Iterable, fmt: str | None, sensor_id: int, opts: ParseOptions,
         threads: int) -> Iterator[tuple[list, ParseStats]]:
    def job(args: tuple[list | bytes, int]) -> tuple[list, ParseStats]:
        stats, parts = ParseStats(), []
        _parse_block(args[0], args[1], fmt, sensor_id, opts, stats, parts)
        return parts, stats

    def numbered() -> Iterator[tuple[list | bytes, int]]:
        start = 0
        for block in blocks:
            yield block, start
            start += count_lines(block)

    if threads <= 1:
        yield from map(job, numbered())
        return
    with ThreadPoolExecutor(threads) as pool:  # closed (threads joined) before returning, error or not
        yield from pool.map(job, numbered())


def parse_lines(
    lines: Iterable[str | bytes] | str | bytes, fmt: str | None = None, sensor_id: int = 0,
    options: ParseOptions | None = None, threads: int | None = None,
) -> tuple[CsiBatch, ParseStats]:
    """Many lines -> (CsiBatch in input order, ParseStats). Non-CSI and bad lines are counted and skipped.

    Text (str or bytes) is cut into lines at newlines ("\\r\\n" too). `threads`: blocks parse in this many
    threads (pyarrow and numpy release the GIL); default 1.
    """
    if fmt is not None:
        check_format(fmt)
    opts = options or ParseOptions()
    if isinstance(lines, str):
        lines = lines.encode("utf-8", "surrogatepass")
    blocks = text_blocks(bytes(lines)) if isinstance(lines, bytes | bytearray) else list_blocks(lines)
    workers = min(threads or 1, os.cpu_count() or 1)
    stats, parts = ParseStats(), []
    for pt, st in _run(blocks, fmt, sensor_id, opts, workers):
        stats.add(st)
        parts += pt
    return concat(parts), stats


def parse_stream(f: BinaryIO, fmt: str | None = None, sensor_id: int = 0, options: ParseOptions | None = None,
                 block_bytes: int = BLOCK_BYTES) -> Iterator[tuple[CsiBatch, ParseStats]]:
    """A file read block by block -> (CsiBatch, ParseStats) per block; line numbers run on across blocks."""
    if fmt is not None:
        check_format(fmt)
    opts = options or ParseOptions()
    for parts, stats in _run(stream_blocks(f, block_bytes), fmt, sensor_id, opts, 1):
        yield concat(parts), stats
