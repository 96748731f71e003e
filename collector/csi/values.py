"""The int8 data of many lines at once: the `[...]` texts of a pyarrow string column -> (N, width) int8.

`read_values` gives None whenever it is not sure (a value out of int8, a token that is not an integer, a
line near the length limit): the caller then reads those lines one at a time, which says what is wrong.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

_MARK = 1000  # not an int8: ends each line's values in the joined data text


def _blob(data: pa.ChunkedArray, max_chars: int) -> tuple[bytes, int] | None:
    """Every line's data text back to back (the string column's value buffer), and the line count."""
    data = data.combine_chunks()
    n = len(data)
    offsets = np.frombuffer(data.buffers()[1], np.int32, n + 1, data.offset * 4)
    if n == 0 or np.diff(offsets).max() > max_chars:
        return None
    return data.buffers()[2].to_pybytes()[offsets[0]: offsets[-1]], n


def read_values(data: pa.ChunkedArray, sep: str, max_chars: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(int8 values zero padded (N, width), values per line) of `[v<sep>v...]` texts; None when unsure."""
    got = _blob(data, max_chars)
    if got is None:
        return None
    blob, n = got
    if blob.count(b"[") != n or blob.count(b"]") != n or blob[:1] != b"[":
        return None
    try:
        values = np.fromstring(blob.replace(b"[", b" ").replace(b"]", f"{sep}{_MARK}{sep}".encode()), np.int64,
                               sep=sep)
    except ValueError:
        return None
    marks = np.flatnonzero(values > 127)
    if marks.size != n or (values[marks] != _MARK).any() or values.min() < -128:
        return None
    counts = np.diff(marks, prepend=-1) - 1
    width = int(counts.max())
    if (counts == width).all():
        return values.reshape(n, width + 1)[:, :width].astype(np.int8), counts
    raw = np.zeros((n, width), np.int8)
    raw[np.arange(width) < counts[:, None]] = values[values != _MARK]
    return raw, counts
