"""The int8 data of many lines at once: the `[...]` texts of a pyarrow string column -> (N, width) int8.

An int8 printed in decimal is at most 4 characters ("-128"), so each value is read as one little-endian
32-bit word ending at its last character: bytes before the value are filled with '0', a leading '-' becomes
'0' and sets the sign (a '-' anywhere else is caught by counting the '-' bytes), and the four digit bytes
are combined in two multiply-adds (the usual "SWAR" digit parse). numpy does this for every value of a block
with some twenty whole-array operations, on pieces of about 256 kB so the temporaries stay in the cache.
Anything between values that is not a digit or '-' separates them, so `[v,v]`, `[v, v]` and `[v v ]` read alike.

`read_values` gives None whenever it is not sure (a token longer than 4 characters, a '-' inside a value,
a value outside int8, a line near the length limit): the caller then reads those lines one at a time,
which says what is wrong.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

PIECE_BYTES = 1 << 18
_U32 = np.uint32
_ZEROS = _U32(0x30303030)


def _tokens(text: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """(int8 values, values per line) of whole lines' data texts (each ending with "]"); None when unsure."""
    buf = b"   " + text  # room for the word of a value at the very start
    b = np.frombuffer(buf, np.uint8)
    minus = b == 0x2D
    sep = np.flatnonzero((b - np.uint8(0x30) > 9) ^ minus).astype(np.int32)  # not a digit, not '-'
    length = sep[1:] - sep[:-1]
    length -= 1
    keep = length > 0
    ends = sep[1:][keep]
    length = length[keep]
    if not len(ends) or length.max() > 4 or sep[-1] != len(b) - 1:
        return None  # a value longer than "-128", or text that does not end with a separator
    ends -= 4
    # unaligned 4-byte windows; np.take: some 3x faster than fancy indexing here
    w = np.take(np.ndarray((len(b) - 3,), "<u4", buffer=buf, strides=(1,)), ends)
    first = (4 - length.astype(_U32)) << _U32(3)  # bit offset of the value's first character in its word
    low = (_U32(1) << first) - _U32(1)  # the bytes before the value
    w &= ~low
    w |= low & _ZEROS
    neg = ((w >> first) & _U32(0xFF)) == 0x2D
    w += (neg.astype(_U32) * _U32(3)) << first  # '-' (0x2D) + 3 = '0'
    # a token holds only digits and '-' (all else separates): every '-' must be a token's first character
    if np.count_nonzero(minus) != np.count_nonzero(neg) or (length <= neg).any():
        return None  # a '-' elsewhere than first, or a lone '-'
    w -= _ZEROS
    w = w * _U32(10) + (w >> _U32(8))
    mag = (w & _U32(0xFF)) * _U32(100) + ((w >> _U32(16)) & _U32(0xFF))
    if (mag - neg > 127).any():
        return None  # outside int8 (128 only as -128)
    v = mag.astype(np.int8)  # -128 wraps to itself
    sign = neg.view(np.int8)  # -v as ~v + 1 where negative: far faster than np.negative(..., where=neg)
    v ^= -sign
    v += sign
    closes = np.flatnonzero(b == 0x5D)  # each line's "]", in the same coordinates as the value ends + 3
    counts = np.diff(np.searchsorted(ends, closes - 3), prepend=0)
    return v, counts


def read_values(data: pa.ChunkedArray, sep: str, max_chars: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(int8 values zero padded (N, width), values per line) of `[v<sep>v...]` texts; None when unsure."""
    data = data.combine_chunks()
    n = len(data)
    offsets = np.frombuffer(data.buffers()[1], np.int32, n + 1, data.offset * 4)
    if n == 0 or np.diff(offsets).max() > max_chars:
        return None
    text = data.buffers()[2].to_pybytes()[offsets[0]: offsets[-1]]
    if text.count(b"[") != n or text[-1:] != b"]":
        return None  # (a "]" too many splits a line in two: the count per line below catches it)
    values, counts, pos = [], [], 0
    while pos < len(text):  # pieces of whole lines: each ends at a "]"
        end = text.find(b"]", pos + PIECE_BYTES)
        end = len(text) if end < 0 else end + 1
        got = _tokens(text[pos:end])
        if got is None:
            return None
        values.append(got[0])
        counts.append(got[1])
        pos = end
    v = np.concatenate(values) if len(values) > 1 else values[0]
    counts = np.concatenate(counts) if len(counts) > 1 else counts[0]
    if len(counts) != n:
        return None
    width = int(counts.max())
    if (counts == width).all():
        return v.reshape(n, width), counts
    raw = np.zeros((n, width), np.int8)
    raw[np.arange(width) < counts[:, None]] = v
    return raw, counts
