"""Where the 52 LLTF subcarriers sit in the data a line prints, per format, and I + jQ from those values.

esp-radar prints only the 52 valid subcarriers (in either of two orders); the other formats print a whole
buffer, with the LLTF at the offsets of `layout.py`'s table.
"""

from __future__ import annotations

from dataclasses import dataclass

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


def _real_first(entries: np.ndarray) -> np.ndarray:
    order = np.empty(2 * entries.size, np.int64)
    order[0::2], order[1::2] = 2 * entries + 1, 2 * entries  # real first: a float32 pair viewed as complex64
    return order


def lltf_csi(values: np.ndarray, entries: np.ndarray, invalid: np.ndarray | None) -> np.ndarray:
    """I + jQ from printed (imag, real) pairs; values (..., n) -> complex64 (..., 52)."""
    csi = np.ascontiguousarray(values[..., _real_first(entries)], dtype=np.float32).view(np.complex64)
    if invalid is not None:
        csi[..., invalid] = complex(np.nan, np.nan)
    return csi


@dataclass(frozen=True)
class PendingCsi:
    """The CSI of a block's rows, decoded only when the blocks are joined (`batch.concat`): straight into the
    joined column, so the (N, 52) complex64 of a whole file is written once, not once per block and again."""

    entries: np.ndarray  # as for `lltf_csi`
    mask: np.ndarray  # the subcarriers in the invalid first word
    fwi: np.ndarray  # bool per row: its first word is invalid

    def __len__(self) -> int:
        return len(self.fwi)

    def fill(self, raw: np.ndarray, out: np.ndarray) -> None:
        """Decode the rows' `raw` (N, width) int8 into `out` (N, 52) complex64."""
        out.view(np.float32)[:] = raw[:, _real_first(self.entries)]
        if self.fwi.all():
            out[:, self.mask] = complex(np.nan, np.nan)
        elif self.fwi.any():
            out[np.ix_(self.fwi, self.mask)] = complex(np.nan, np.nan)
