"""What the chip can print in each header column: a line with a value outside is dropped, not recorded.

The ranges are the widths of the fields in Espressif's `wifi_pkt_rx_ctrl_t` and `wifi_csi_info_t`
(docs/csi-formats.md, "Header value ranges"): e.g. rssi and noise_floor signed 8 bits, agc_gain unsigned
8 bits, fft_gain signed 8 bits, channel 4 bits (8 on C5/C6/C61, which have 5 GHz channels), the timestamps
and counters 32 bits. One bad value drops one line: it never reaches a recording column it does not fit.
"""

from __future__ import annotations

import numpy as np

from collector.csi.frame import ESP_CSI_C6

_U32 = (0, 2**32 - 1)
_BIT = (0, 1)
RANGES: dict[str, tuple[int, int]] = {
    "seq": _U32, "log_timestamp": _U32, "taget_seq": _U32, "timestamp": _U32,
    "rssi": (-128, 127), "noise_floor": (-128, 127), "fft_gain": (-128, 127), "agc_gain": (0, 255),
    "rate": (0, 31), "sig_mode": (0, 3), "mcs": (0, 127), "cwb": _BIT, "smoothing": _BIT, "not_sounding": _BIT,
    "aggregation": _BIT, "stbc": (0, 3), "fec_coding": _BIT, "sgi": _BIT, "ampdu_cnt": (0, 255),
    "channel": (0, 15), "secondary_channel": (0, 2), "ant": (0, 3), "sig_len": (0, 4095), "rx_state": (0, 255),
    "len": (0, 65535), "first_word_invalid": _BIT, "real_time_set": _BIT,
}
_C6 = {"channel": (0, 255)}


def field_range(name: str, fmt: str | None = None) -> tuple[int, int] | None:
    """(lowest, highest) a chip prints in column `name` of format `fmt`; None for a column without a limit."""
    if fmt == ESP_CSI_C6 and name in _C6:
        return _C6[name]
    return RANGES.get(name)


def describe_range(name: str, fmt: str | None = None) -> str:
    r = field_range(name, fmt)
    return "no limit" if r is None else f"the chip prints {r[0]}..{r[1]}"


def first_out_of_range(values: dict[str, int], fmt: str) -> tuple[str, int] | None:
    """(column, value) of the first integer column outside its range, in column order; None if all fit."""
    for name, v in values.items():
        r = field_range(name, fmt)
        if r is not None and not r[0] <= v <= r[1]:
            return name, v
    return None


def bounds(names: list[str] | tuple[str, ...], fmt: str) -> tuple[np.ndarray, np.ndarray]:
    """int64 (low, high) per column of `names` (columns without a limit get the whole int64 range)."""
    lo = np.full(len(names), np.iinfo(np.int64).min, np.int64)
    hi = np.full(len(names), np.iinfo(np.int64).max, np.int64)
    for i, name in enumerate(names):
        r = field_range(name, fmt)
        if r is not None:
            lo[i], hi[i] = r
    return lo, hi
