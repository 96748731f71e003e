"""Where the 52 LLTF subcarriers sit in the data a line prints, per format, and I + jQ from those values.

esp-radar prints only the 52 valid subcarriers (in either of two orders); the other formats print a whole
buffer, with the LLTF at the offsets of `layout.py`'s table.
"""

from __future__ import annotations

import numpy as np

from collector.csi import layout
from collector.csi.columns import ParseOptions
from collector.csi.frame import ESP_CSI_C6, ESP_RADAR, N_LLTF


def lltf_pairs(fmt: str, secondary_channel: int, opts: ParseOptions) -> tuple[np.ndarray, int, np.ndarray]:
    """(entry index of each LLTF subcarrier in the printed data, values needed, first-word mask)."""
    chip = layout.ESP32C6 if fmt == ESP_CSI_C6 else layout.ESP32
    mask = layout.first_word_mask(secondary_channel, chip)
    if fmt == ESP_RADAR:
        return layout.filtered_order(opts.reversed_radar), 2 * N_LLTF, mask
    return layout.lltf_entries(secondary_channel, chip), layout.LLTF_BUFFER_BYTES[chip], mask


def lltf_csi(values: np.ndarray, entries: np.ndarray, invalid: np.ndarray | None) -> np.ndarray:
    """I + jQ from printed (imag, real) pairs; values (..., n) -> complex64 (..., 52)."""
    order = np.empty(2 * entries.size, np.int64)
    order[0::2], order[1::2] = 2 * entries + 1, 2 * entries  # real first: a float32 pair viewed as complex64
    csi = np.ascontiguousarray(values[..., order], dtype=np.float32).view(np.complex64)
    if invalid is not None:
        csi[..., invalid] = complex(np.nan, np.nan)
    return csi
