"""One CSI line (a UDP datagram, a serial line) -> CsiFrame, or the reason it was skipped.

A line is identified by itself: the number of columns before the data and how the data is written. Every
variant real tools print parses (docs/csi-formats.md): the four column layouts with or without a header
(the firmware's own header names too), data as `"[v,v,...]"`, `"[v, v, ...]"`, `[v v ... ]` or base64,
esp-radar's log timestamp replaced by the desktop tool's wall-clock text, CRLF line ends, and text glued
before `CSI_DATA` (a log prefix, a prompt; the last `CSI_DATA` on the line starts the line, so the tail of a
line cut off by a reboot before it is dropped with the cut line). A header value the chip cannot print
(`limits.py`) drops the line with the field and value named.

Well-formed esp-radar lines (what our sensors send) take a fast path (`radar_fast.py`) that gives the same
frame; anything else comes here.
"""

from __future__ import annotations

import base64
import binascii
import math
import re
from datetime import UTC, datetime

import numpy as np

from collector.csi.columns import (
    COLUMNS,
    DEFAULTS,
    FLOAT_COLUMNS,
    FRAME_COLUMNS,
    HEADERS,
    INT_FIELDS,
    KNOWN_HEADERS,
    STRING_COLUMNS,
    WALL_CLOCK_COLUMN,
    ParseOptions,
    check_format,
)
from collector.csi.frame import CSI_TOOL, ESP_RADAR, CsiFrame
from collector.csi.limits import first_out_of_range
from collector.csi.printed import lltf_csi, lltf_pairs
from collector.csi.radar_fast import parse_radar
from collector.csi.stats import GARBAGE, NON_UTF8, NOT_CSI, OUT_OF_RANGE, OVERSIZED, TRUNCATED, Rejected

MAX_LINE_CHARS = 8192  # the longest real line (HT40 STBC, 612 values) is about 3,500 characters
MARK = "CSI_DATA"

# (number of columns before the data, data quoted or base64) -> format
BY_SHAPE = {(len(c), f != CSI_TOOL): f for f, c in COLUMNS.items()}
_HEADER_SHAPE = {len(h.split(",")): f for f, h in HEADERS.items()}
_BASE64 = re.compile(r"[A-Za-z0-9+/]+={0,2}")
_BASE64_LLTF = 140  # base64 characters of the 104 bytes of the LLTF, the least any format prints
_DEFAULT_OPTIONS = ParseOptions()  # read only


def header_format(line: str) -> str | None:
    """The format a header line names (one of the known headers, or the shape of one); None otherwise."""
    known = KNOWN_HEADERS.get(line)
    if known is not None:
        return known
    fmt = _HEADER_SHAPE.get(line.count(",") + 1)
    return fmt if line.rsplit(",", 1)[-1] == ("CSI_DATA" if fmt == CSI_TOOL else "data") else None


def detect_format(line: str | bytes) -> str | None:
    """The format named by a header line or shown by a CSI line; None for anything else."""
    if isinstance(line, bytes | bytearray):
        line = line.decode("utf-8", "replace")
    line = line.strip()
    if line.startswith("type,"):
        return header_format(line)
    start = line.rfind(MARK + ",")
    if start < 0:
        return None
    line = line[start:]
    head, bracket, _ = line.partition("[")
    if bracket:
        return BY_SHAPE.get((head.count(","), head.endswith('"')))
    return BY_SHAPE.get((line.count(","), True))  # base64 data


def wall_clock(text: str) -> float | None:
    """Seconds since 1970 of the desktop tool's `%Y-%m-%d %H:%M:%S.%f` text read as UTC; None for other text.

    The file does not say the host's time zone; only differences between frames matter to a recording.
    """
    if len(text) < 19 or text[4] != "-" or text[10] != " ":
        return None
    try:
        return datetime.fromisoformat(text).replace(tzinfo=UTC).timestamp()
    except ValueError:
        return None


def _split(line: str, fmt: str | None) -> tuple[str, list[str], str, bool] | str:
    """(format, metadata fields, data body, data is base64) or a failure reason."""
    head, bracket, data = line.partition("[")
    if not bracket:  # base64 data, or a line cut before its data
        parts = line.split(",")
        detected = BY_SHAPE.get((len(parts) - 1, True))
        body = parts[-1].strip('"')
        if detected is None or len(body) < _BASE64_LLTF or len(body) % 4 or not _BASE64.fullmatch(body):
            return TRUNCATED  # a cut line whose last column happens to look like base64 too
        if fmt is not None and detected != fmt:
            return GARBAGE
        return detected, parts[:-1], body, True
    quoted = head.endswith('"')
    fields = head.split(",")[:-1]
    detected = BY_SHAPE.get((len(fields), quoted))
    if detected is None or (fmt is not None and detected != fmt):
        return GARBAGE
    end = ']"' if quoted else "]"
    if not data.endswith(end):
        return TRUNCATED
    return detected, fields, data[: -len(end)], False


def _columns(fmt: str, fields: list[str]) -> tuple[dict, float | None] | Rejected:
    """Header columns by name (ints, floats, strings) and the wall clock where the line has one."""
    cols: dict = {}
    wall = None
    try:
        for name, text in zip(COLUMNS[fmt], fields, strict=True):
            if name in STRING_COLUMNS:
                cols[name] = text
            elif name in FLOAT_COLUMNS:
                cols[name] = v = float(text)
                if not math.isfinite(v):
                    return Rejected(OUT_OF_RANGE, name, text)
            else:
                try:
                    cols[name] = int(text)
                except ValueError:
                    if name != WALL_CLOCK_COLUMN or (wall := wall_clock(text)) is None:
                        raise
    except ValueError:
        return Rejected(GARBAGE)
    bad = first_out_of_range({k: v for k, v in cols.items() if type(v) is int}, fmt)
    if bad is not None:
        return Rejected(OUT_OF_RANGE, *bad)
    return cols, wall


def _values(fmt: str, body: str, is_base64: bool) -> np.ndarray | str:
    if is_base64:
        try:
            return np.frombuffer(base64.b64decode(body, validate=True), np.int8).astype(np.int64)
        except (binascii.Error, ValueError):
            return GARBAGE
    tokens = body.split() if fmt == CSI_TOOL else body.split(",")
    try:
        values = np.array([int(t) for t in tokens], dtype=np.int64)
    except (ValueError, OverflowError):
        return GARBAGE
    if values.size and (values.min() < -128 or values.max() > 127):
        return GARBAGE
    return values


def parse_one(line: str, fmt: str | None, sensor_id: int, host_time: float | None,
              opts: ParseOptions) -> CsiFrame | str:
    """The general path for a decoded line: CsiFrame, or a skip reason (a ParseStats field name)."""
    if len(line) > MAX_LINE_CHARS:
        return OVERSIZED
    line = line.strip()
    if not line.startswith(MARK):
        start = -1 if line.startswith("type,") else line.rfind(MARK + ",")
        if start < 0:
            return NOT_CSI
        line = line[start:]
    split = _split(line, fmt)
    if isinstance(split, str):
        return split
    fmt, fields, body, is_base64 = split
    columns = _columns(fmt, fields)
    if isinstance(columns, str):
        return columns
    cols, wall = columns
    values = _values(fmt, body, is_base64)
    if isinstance(values, str):
        return values
    entries, need, mask = lltf_pairs(fmt, cols.get("secondary_channel", 0), opts)
    if values.size < need:
        return TRUNCATED
    fwi = bool(cols["first_word_invalid"]) if "first_word_invalid" in cols else opts.csi_tool_first_word_invalid
    extra = {k: v for k, v in cols.items() if k not in FRAME_COLUMNS}
    if host_time is None:
        host_time = 0.0 if wall is None else wall
    return CsiFrame(
        sensor_id=sensor_id, host_time=host_time, **{k: int(cols.get(k, DEFAULTS.get(k, 0))) for k in INT_FIELDS},
        agc_gain=cols.get("agc_gain"), fft_gain=cols.get("fft_gain"),
        first_word_invalid=fwi, csi=lltf_csi(values, entries, mask if fwi else None), raw=values.astype(np.int8),
        fmt=fmt, compensated=opts.compensated, mac=cols["mac"], extra=extra,
    )


def try_parse_line(
    line: str | bytes, fmt: str | None = None, sensor_id: int = 0, host_time: float | None = None,
    options: ParseOptions | None = None,
) -> CsiFrame | str:
    """Like `parse_line`, but says why a line was skipped: a ParseStats field name ("not_csi", "garbage", ...);
    for "out_of_range" a `Rejected` that also names the field and value."""
    if fmt is not None:
        check_format(fmt)
    opts = options or _DEFAULT_OPTIONS
    if fmt is None or fmt == ESP_RADAR:
        frame = parse_radar(line, MAX_LINE_CHARS, sensor_id, host_time or 0.0, opts)
        if frame is not None:
            return frame
    if isinstance(line, bytes | bytearray | memoryview):
        try:
            line = bytes(line).decode("utf-8")
        except UnicodeDecodeError:
            return NON_UTF8
    return parse_one(line, fmt, sensor_id, host_time, opts)


def parse_line(
    line: str | bytes, fmt: str | None = None, sensor_id: int = 0, host_time: float | None = None,
    options: ParseOptions | None = None,
) -> CsiFrame | None:
    """One CSI line (or UDP datagram) -> CsiFrame; None when it is not a valid CSI line.

    `host_time`: the host's receive time; None: the line's wall clock where it has one, else 0.
    """
    if fmt is None or fmt == ESP_RADAR:  # the common case first, without the wrapper's checks
        frame = parse_radar(line, MAX_LINE_CHARS, sensor_id, host_time or 0.0, options or _DEFAULT_OPTIONS)
        if frame is not None:
            return frame
    result = try_parse_line(line, fmt, sensor_id, host_time, options)
    return None if isinstance(result, str) else result
