"""The int8 data of many lines at once: the `[...]` texts of a pyarrow string column -> (N, width) int8.

An int8 printed in decimal is at most 4 characters ("-128"), so each value is read as one little-endian
32-bit word ending at its last character: bytes before the value are filled with '0', a leading '-' becomes
'0' and sets the sign, four digit bytes are checked at once and combined in two multiply-adds (the usual
"SWAR" digit parse). numpy does this for every value of a block with some twenty whole-array operations,
on pieces of about 256 kB so the temporaries stay in the cache. Anything between values that is not a digit
or '-' separates them, so `[v,v]`, `[v, v]` and `[v v ]` read alike.

`read_values` gives None whenever it is not sure (a token longer than 4 characters, a '-' inside a value,
a value outside int8, a line near the length limit): the caller then reads those lines one at a time,
which says what is wrong.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

PIECE_BYTES = 1 << 18
_U32 = np.uint32
_LOW = np.array([0xFFFFFFFF, 0x00FFFFFF, 0x0000FFFF, 0x000000FF, 0], _U32)  # bytes before a value of length L
_FIRST = np.array([0, 24, 16, 8, 0], _U32)  # bit offset of the value's first character
_MINUS_TO_ZERO = np.array([0, 3 << 24, 3 << 16, 3 << 8, 3], _U32)  # '-' (0x2D) + 3 = '0' at that byte
_ZEROS, _HIGH, _SIX = _U32(0x30303030), _U32(0xF0F0F0F0), _U32(0x06060606)


def _tokens(text: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """(int16 values, end offset in `text` of each) of the integer tokens of `text`; None when unsure."""
    buf = b"   " + text  # room for the word of a value at the very start
    b = np.frombuffer(buf, np.uint8)
    sep = np.flatnonzero((b - np.uint8(0x30) > 9) & (b != 0x2D))  # not a digit, not '-'
    length = np.diff(sep)
    length -= 1
    keep = length > 0
    ends = sep[1:][keep]
    length = length[keep]
    if not len(ends) or length.max() > 4 or sep[-1] != len(b) - 1:
        return None  # a value longer than "-128", or text that does not end with a separator
    ends -= 4
    w = np.ndarray((len(b) - 3,), "<u4", buffer=buf, strides=(1,))[ends]  # unaligned 4-byte windows
    low = _LOW[length]
    w &= ~low
    w |= low & _ZEROS
    neg = ((w >> _FIRST[length]) & _U32(0xFF)) == 0x2D
    w += _MINUS_TO_ZERO[length] * neg
    if not (((w & _HIGH) == _ZEROS) & (((w + _SIX) & _HIGH) == _ZEROS)).all() or (length <= neg).any():
        return None  # a '-' elsewhere than first, or a lone '-'
    w -= _ZEROS
    w = w * _U32(10) + (w >> _U32(8))
    v = ((w & _U32(0xFF)) * _U32(100) + ((w >> _U32(16)) & _U32(0xFF))).astype(np.int16)
    np.negative(v, out=v, where=neg)
    return v, ends + 1  # end offset in `text` (the 3 bytes of room and the 4-byte window cancel)


def read_values(data: pa.ChunkedArray, sep: str, max_chars: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(int8 values zero padded (N, width), values per line) of `[v<sep>v...]` texts; None when unsure."""
    data = data.combine_chunks()
    n = len(data)
    offsets = np.frombuffer(data.buffers()[1], np.int32, n + 1, data.offset * 4).astype(np.int64)
    if n == 0 or np.diff(offsets).max() > max_chars:
        return None
    text = data.buffers()[2].to_pybytes()[offsets[0]: offsets[-1]]
    offsets -= offsets[0]
    if text.count(b"[") != n or text.count(b"]") != n:
        return None
    values, ends, pos = [], [], 0
    while pos < len(text):  # pieces end at a line's "]"
        end = text.find(b"]", pos + PIECE_BYTES)
        end = len(text) if end < 0 else end + 1
        got = _tokens(text[pos:end])
        if got is None:
            return None
        values.append(got[0])
        ends.append(got[1] + pos)
        pos = end
    v, e = np.concatenate(values), np.concatenate(ends)
    if v.max() > 127 or v.min() < -128:
        return None
    counts = np.diff(np.searchsorted(e, offsets))  # values whose end lies inside each line's text
    width = int(counts.max())
    if (counts == width).all():
        return v.reshape(n, width).astype(np.int8), counts
    raw = np.zeros((n, width), np.int8)
    raw[np.arange(width) < counts[:, None]] = v
    return raw, counts
