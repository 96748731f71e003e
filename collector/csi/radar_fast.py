"""A fast path for the line shape our sensors send: one esp-radar line (29 columns, quoted int8 data).

A simulated mission pushes ~900k such datagrams through `parse_line` in the mission's own process, where the
general parser (per-column dict, one `int()` per value) costs ~50 us each. `parse_radar` gives a CsiFrame equal
field by field to the general path's, or None for "not sure": a line that is not plain ASCII, has an odd number,
a value out of range (`limits.py`), ... goes to the general path, which alone says what is wrong with it. So bad
lines are handled exactly as before by construction; tests check that both paths agree on valid and mutated lines.
"""

from __future__ import annotations

from operator import itemgetter

import numpy as np

from collector.csi import layout
from collector.csi.columns import COLUMNS, FRAME_COLUMNS, STRING_COLUMNS, ParseOptions
from collector.csi.frame import ESP_RADAR, N_LLTF, CsiFrame
from collector.csi.limits import RANGES, bounds

_NAMES = COLUMNS[ESP_RADAR]
_MAC = _NAMES.index("mac")  # 5: type, seq, log_timestamp, taget_seq, taget, mac; then 23 integer columns
_TAIL = _NAMES[_MAC + 1:]
_FRAME_TAIL = "rssi rate sig_mode mcs cwb noise_floor channel timestamp agc_gain fft_gain".split()
_frame_ints = itemgetter(*(_TAIL.index(c) for c in _FRAME_TAIL))
_SECONDARY, _FWI = _TAIL.index("secondary_channel"), _TAIL.index("first_word_invalid")
# `extra`: the columns without a CsiFrame field, in column order as the general path keeps them
_EXTRA_TAIL = tuple(c for c in _TAIL if c not in FRAME_COLUMNS)
_extra_ints = itemgetter(*(_TAIL.index(c) for c in _EXTRA_TAIL))
assert [c for c in _NAMES[:_MAC] if c not in FRAME_COLUMNS] == ["log_timestamp", "taget_seq", "taget"]
assert set(_FRAME_TAIL) | {"secondary_channel", "first_word_invalid"} | set(_EXTRA_TAIL) == set(_TAIL)
assert not STRING_COLUMNS & set(_TAIL) and set(_TAIL) <= set(RANGES)
# One unsigned compare per column: value - low wraps below zero to a huge uint64. np.fromstring saturates an
# int64 overflow, which lands outside every range too: such lines go to int() in the general path.
_LOW, _HIGH = bounds(_TAIL, ESP_RADAR)
_SPAN = (_HIGH - _LOW).astype(np.uint64)
_U32 = 2**32


def _real_first(reversed_order: bool) -> np.ndarray:
    """Index into the printed (imag, real) pairs that yields (real, imag) per subcarrier in frequency order."""
    entries = layout.filtered_order(reversed_order)
    order = np.empty(2 * N_LLTF, np.intp)
    order[0::2], order[1::2] = 2 * entries + 1, 2 * entries
    return order


_ORDER = {rev: _real_first(rev) for rev in (False, True)}
_INVALID = {sec: np.flatnonzero(layout.first_word_mask(sec)) for sec in (0, 1, 2)}
_NUMBER_CHARS = b"0123456789, -"


def _int_values(body: bytes) -> np.ndarray | None:
    """The values of `[int(t) for t in body.split(b",")]` as int64, or None where that is not certain.

    np.fromstring reads the plain case ~10x faster than int() per token, but it is lenient where int() is
    not: a token of only spaces or "-" reads as 0, and "- 5" as -5. Those shapes are refused first; on what
    is left (digits, minus signs, spaces, commas) fromstring reads as int() would or raises (checked for every
    such string up to 9 characters), and the count check catches a token it would read as two.
    """
    if body.translate(None, _NUMBER_CHARS) or b"- " in body or body[-1:] == b"-":
        return None
    digits = body.translate(None, b" -")
    if not digits or digits[:1] == b"," or digits[-1:] == b"," or b",," in digits:
        return None  # a token without a digit
    try:
        values = np.fromstring(body, np.int64, sep=",")
    except ValueError:
        return None
    return values if values.size == digits.count(b",") + 1 else None


def parse_radar(line: str | bytes | bytearray | memoryview, max_chars: int, sensor_id: int, host_time: float,
                opts: ParseOptions) -> CsiFrame | None:
    """A well-formed esp-radar line -> CsiFrame (as the general parser gives it); None: ask the general parser."""
    if isinstance(line, str):
        if not line.isascii():
            return None
        text = line
    else:
        blob = bytes(line)
        if not blob.isascii():
            return None
        text = blob.decode("ascii")
    if len(text) > max_chars or not text.startswith("CSI_DATA"):
        return None
    if text[-1:] != '"':
        text = text.rstrip("\r\n")  # a serial line's end; anything else stripped is the general path's call
    head, quote, data = text.partition('"[')
    if not quote or "[" in head or data[-2:] != ']"':
        return None
    if head.count(",") != len(_NAMES):
        return None  # not 29 columns, each followed by a comma, then the quoted data
    _, seq, log_timestamp, taget_seq, taget, mac, tail = head.split(",", _MAC + 1)
    # The 23 integer columns after the MAC and the data in one read: "<ints>," + "<values>".
    numbers = _int_values((tail + data[:-2]).encode("ascii"))
    if numbers is None or numbers.size < len(_TAIL) + 2 * N_LLTF:
        return None
    values = numbers[len(_TAIL):]
    if np.minimum.reduce(values) < -128 or np.maximum.reduce(values) > 127:  # (ufuncs: no method wrapper)
        return None
    tail_ints = numbers[: len(_TAIL)]
    if np.greater(np.subtract(tail_ints, _LOW).view(np.uint64), _SPAN).any():
        return None
    try:
        head_ints = int(seq), int(log_timestamp), int(taget_seq)
    except ValueError:
        return None
    if not (0 <= head_ints[0] < _U32 and 0 <= head_ints[1] < _U32 and 0 <= head_ints[2] < _U32):
        return None
    ints = tail_ints.tolist()
    secondary = ints[_SECONDARY]
    raw = values.astype(np.int8)
    csi = raw[_ORDER[opts.reversed_radar]].astype(np.float32).view(np.complex64)
    fwi = bool(ints[_FWI])
    if fwi:
        csi[_INVALID[secondary]] = complex(np.nan, np.nan)
    rssi, rate, sig_mode, mcs, cwb, noise_floor, channel, timestamp, agc_gain, fft_gain = _frame_ints(ints)
    extra = {"log_timestamp": head_ints[1], "taget_seq": head_ints[2], "taget": taget}
    extra.update(zip(_EXTRA_TAIL, _extra_ints(ints), strict=True))
    return CsiFrame(
        sensor_id=sensor_id, seq=head_ints[0], host_time=host_time, timestamp=timestamp, rssi=rssi,
        noise_floor=noise_floor, agc_gain=agc_gain, fft_gain=fft_gain, channel=channel,
        secondary_channel=secondary, cwb=cwb, first_word_invalid=fwi, csi=csi, raw=raw, fmt=ESP_RADAR,
        compensated=opts.compensated, mac=mac, rate=rate, sig_mode=sig_mode, mcs=mcs, extra=extra,
    )
