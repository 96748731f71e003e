"""Where the 52 LLTF subcarriers sit in an ESP CSI buffer (docs/csi-formats.md#the-csi-buffer), and
the vectorised decode of stored raw rows.

A raw buffer is a list of int8 pairs (imaginary, real), one pair ("entry") per subcarrier. Espressif's
esp-radar sub-carrier table gives the valid byte ranges [start, end) per secondary channel and buffer
length; the LLTF ranges are listed in frequency order (-26..-1 first, then +1..+26), which is the order
of `CsiFrame.csi`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from collector.csi.frame import N_LLTF

Range = tuple[int, int]  # [start, end) in bytes

ESP32 = "esp32"  # ESP32 / S2 / S3 / C3
ESP32C6 = "esp32c6"  # C5 / C6 / C61

SECONDARY_NONE = 0
SECONDARY_ABOVE = 1
SECONDARY_BELOW = 2

FIRST_WORD_BYTES = 4  # `first_word_invalid`: the first 4 bytes of the buffer are garbage


@dataclass(frozen=True)
class BufferLayout:
    chip: str
    secondary: str  # "none" or "below/above"
    mode: str
    length: int  # total bytes
    lltf: tuple[Range, ...]
    ht_ltf: tuple[Range, ...] = ()
    stbc_ht_ltf: tuple[Range, ...] = ()


_NONE_LLTF = ((76, 128), (2, 54))
_SEC_LLTF = ((12, 64), (66, 118))

LAYOUTS: tuple[BufferLayout, ...] = (
    BufferLayout(ESP32, "none", "non-HT 20", 128, _NONE_LLTF),
    BufferLayout(ESP32, "none", "HT20", 256, _NONE_LLTF, ((200, 256), (130, 186))),
    BufferLayout(ESP32, "none", "HT20 STBC", 384, _NONE_LLTF, ((200, 256), (130, 186)), ((258, 314), (328, 384))),
    BufferLayout(ESP32, "below/above", "non-HT 20", 128, _SEC_LLTF),
    BufferLayout(ESP32, "below/above", "HT20", 256, _SEC_LLTF, ((132, 188), (190, 246))),
    BufferLayout(ESP32, "below/above", "HT20 STBC", 380, _SEC_LLTF, ((132, 188), (190, 246)), ((256, 312), (314, 370))),
    BufferLayout(ESP32, "below/above", "HT40", 384, _SEC_LLTF, ((268, 324), (326, 382), (132, 188), (190, 246))),
    BufferLayout(
        ESP32, "below/above", "HT40 STBC", 612, _SEC_LLTF,
        ((254, 310), (312, 368), (132, 188), (190, 246)), ((496, 552), (554, 610), (374, 430), (432, 488)),
    ),
    # C5/C6/C61: only non-HT 20 is known here. Assumption (as for the ESP32 table): the first range is -26..-1.
    BufferLayout(ESP32C6, "none", "non-HT 20", 106, ((0, 52), (52, 104))),
)

# Bytes a buffer needs to hold the whole LLTF, and the shortest buffer a sensor prints (non-HT 20), per chip.
# Every longer buffer starts with the same LLTF.
LLTF_BUFFER_BYTES = {ESP32: 128, ESP32C6: 104}
SHORTEST_BUFFER_BYTES = {ESP32: 128, ESP32C6: 106}


def _secondary_name(secondary_channel: int) -> str:
    if secondary_channel == SECONDARY_NONE:
        return "none"
    if secondary_channel in (SECONDARY_ABOVE, SECONDARY_BELOW):
        return "below/above"
    raise ValueError(f"secondary_channel must be 0 (none), 1 (above) or 2 (below), got {secondary_channel!r}")


def find_layout(secondary_channel: int, length: int, chip: str = ESP32) -> BufferLayout | None:
    """The table row for this buffer, or None where the table has no such length."""
    name = _secondary_name(secondary_channel) if chip == ESP32 else "none"
    for layout in LAYOUTS:
        if layout.chip == chip and layout.secondary == name and layout.length == length:
            return layout
    return None


def lltf_entries(secondary_channel: int, chip: str = ESP32) -> np.ndarray:
    """Buffer entry (pair) index of each LLTF subcarrier, in frequency order: int (52,).

    The LLTF position depends only on the secondary channel (and chip), not on the buffer length.
    """
    if chip == ESP32:
        ranges = _NONE_LLTF if _secondary_name(secondary_channel) == "none" else _SEC_LLTF
    elif chip == ESP32C6:
        ranges = LAYOUTS[-1].lltf
    else:
        raise ValueError(f"unknown chip {chip!r} (expected {ESP32!r} or {ESP32C6!r})")
    entries = np.concatenate([np.arange(start // 2, end // 2) for start, end in ranges])
    assert entries.size == N_LLTF
    return entries


def first_word_mask(secondary_channel: int, chip: str = ESP32) -> np.ndarray:
    """bool (52,): the LLTF subcarriers that lie in the invalid first word (frequency order)."""
    return lltf_entries(secondary_channel, chip) * 2 < FIRST_WORD_BYTES


def filtered_order(reversed_order: bool = False) -> np.ndarray:
    """Entry index of each LLTF subcarrier (frequency order) in esp-radar data that holds only the 52.

    Default: already in frequency order. `reversed_order`: the older esp-radar order (+1..+26 first).
    """
    freq = np.arange(N_LLTF)
    if not reversed_order:
        return freq
    half = N_LLTF // 2
    return np.where(freq < half, freq + half, freq - half)


def pick_lltf(raw: np.ndarray, secondary_channel: int, length: int | None = None, chip: str = ESP32) -> np.ndarray:
    """The 52 LLTF subcarriers, I + jQ, frequency order, from full raw buffers int8 (..., n) -> complex64 (..., 52).

    `length` (the `len` column) is checked against the table when given; the buffer must hold the LLTF.
    """
    raw = np.asarray(raw)
    need = LLTF_BUFFER_BYTES[chip]
    if raw.shape[-1] < need:
        raise ValueError(f"raw CSI buffer has {raw.shape[-1]} bytes, the LLTF needs {need}")
    if length is not None and find_layout(secondary_channel, length, chip) is None:
        raise ValueError(f"no {chip} layout with secondary_channel={secondary_channel} and len={length}")
    entries = lltf_entries(secondary_channel, chip)
    imag = raw[..., 2 * entries].astype(np.float32)
    real = raw[..., 2 * entries + 1].astype(np.float32)
    return (real + 1j * imag).astype(np.complex64)


def _decode_byte_tables() -> np.ndarray:
    """Byte offset of the imaginary part of each LLTF subcarrier (frequency order), per `raw_kind`."""
    return 2 * np.stack([filtered_order(False), filtered_order(True),
                         lltf_entries(SECONDARY_NONE), lltf_entries(SECONDARY_ABOVE)])


_DECODE_TABLES = _decode_byte_tables()
_FIRST_WORD_NONE = first_word_mask(SECONDARY_NONE)  # subcarrier +1 when there is no secondary channel


def raw_kind(length: np.ndarray, secondary: np.ndarray, reversed_order: bool = False) -> np.ndarray:
    """Layout kind per row, -1 where the raw length is not decodable.

    Kinds: 0 only the 52 LLTF pairs (104 bytes) in frequency order, 1 the same in the older reversed
    order (`filtered_order(True)`), 2 a full ESP32 buffer (>= 128 bytes) with no secondary channel,
    3 a full buffer with a secondary channel.
    """
    filtered = 1 if reversed_order else 0
    kind = np.where(np.asarray(secondary) == SECONDARY_NONE, 2, 3)
    full = LLTF_BUFFER_BYTES[ESP32]
    return np.where(np.asarray(length) == 2 * N_LLTF, filtered, np.where(np.asarray(length) >= full, kind, -1))


def decode_lltf(values: np.ndarray, offsets: np.ndarray, secondary: np.ndarray, first_word_invalid: np.ndarray,
                reversed_order: bool = False) -> np.ndarray:
    """Raw int8 rows (flat `values`, `offsets` of N+1) -> (N, 52) complex64 in frequency order.

    Pairs are imaginary first. Where the first word is invalid and there is no secondary channel, the
    subcarrier it covers (+1) becomes NaN. Raises ValueError on a length that is neither 104 nor a full
    buffer (>= 128 bytes).
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    lengths = np.diff(offsets)
    secondary = np.asarray(secondary)
    kind = raw_kind(lengths, secondary, reversed_order)
    if (kind < 0).any():
        bad = int(lengths[kind < 0][0])
        raise ValueError(f"raw CSI of {bad} bytes: expected {2 * N_LLTF} (LLTF only) or a full buffer "
                         f"(>= {LLTF_BUFFER_BYTES[ESP32]})")
    imag_at = offsets[:-1, None] + _DECODE_TABLES[kind]
    v = np.asarray(values).view(np.int8)
    out = np.empty(imag_at.shape, np.complex64)
    out.real, out.imag = v[imag_at + 1], v[imag_at]
    rows = np.asarray(first_word_invalid, bool) & (secondary == SECONDARY_NONE)
    out[rows[:, None] & _FIRST_WORD_NONE[None, :]] = np.nan
    return out
