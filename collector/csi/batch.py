"""`CsiBatch`: many frames as columns (one numpy array per CsiFrame field), and how to build and join them."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from collector.csi.columns import FLOAT_COLUMNS, INT_FIELDS, STRING_COLUMNS
from collector.csi.frame import N_LLTF, CsiFrame
from collector.csi.printed import PendingCsi

BATCH_INT = ("sensor_id",) + INT_FIELDS


@dataclass
class CsiBatch:
    """Columnar frames: one entry per frame, CsiFrame's field names; gains float with NaN for missing."""

    sensor_id: np.ndarray
    seq: np.ndarray
    host_time: np.ndarray
    timestamp: np.ndarray
    rssi: np.ndarray
    noise_floor: np.ndarray
    agc_gain: np.ndarray
    fft_gain: np.ndarray
    channel: np.ndarray
    secondary_channel: np.ndarray
    cwb: np.ndarray
    first_word_invalid: np.ndarray
    csi: np.ndarray  # complex64 (N, 52)
    raw: np.ndarray  # int8 (N, max raw length), zero padded
    raw_len: np.ndarray  # values printed per frame
    fmt: np.ndarray
    compensated: np.ndarray
    mac: np.ndarray
    rate: np.ndarray
    sig_mode: np.ndarray
    mcs: np.ndarray
    wall_clock: np.ndarray  # bool: host_time is the line's own wall-clock text (Espressif's desktop tool)
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # other columns (float NaN / None where absent)

    def __len__(self) -> int:
        return len(self.seq)

    @property
    def amplitude(self) -> np.ndarray:
        return np.abs(self.csi)

    def __getitem__(self, i: int) -> CsiFrame:
        extra = {}
        for k, col in self.extra.items():
            v = col[i]
            if v is None or (isinstance(v, float) and np.isnan(v)):
                continue
            v = v.item() if isinstance(v, np.generic) else v
            extra[k] = int(v) if isinstance(v, float) and v.is_integer() and k not in FLOAT_COLUMNS else v
        gain = {k: None if np.isnan(v := getattr(self, k)[i]) else int(v) for k in ("agc_gain", "fft_gain")}
        return CsiFrame(
            **{k: int(getattr(self, k)[i]) for k in BATCH_INT}, **gain, host_time=float(self.host_time[i]),
            first_word_invalid=bool(self.first_word_invalid[i]), csi=self.csi[i].copy(),
            raw=self.raw[i, : self.raw_len[i]].copy(), fmt=str(self.fmt[i]), compensated=bool(self.compensated[i]),
            mac=str(self.mac[i]), extra=extra,
        )

    def frames(self) -> Iterable[CsiFrame]:
        return (self[i] for i in range(len(self)))

    def take(self, rows: np.ndarray) -> CsiBatch:
        """The frames at `rows` (indices or a bool mask), as a new batch."""
        cols = {k: v[rows] for k, v in vars(self).items() if k != "extra"}
        return CsiBatch(**cols, extra={k: v[rows] for k, v in self.extra.items()})


def columns_from_frames(frames: list[CsiFrame], wall_clock: list[bool] | None = None) -> dict:
    """CsiBatch columns of frames parsed one at a time (`wall_clock`: per frame, host_time is the line's)."""
    n = len(frames)
    width = max((f.raw.size for f in frames), default=0)
    raw = np.zeros((n, width), np.int8)
    for i, f in enumerate(frames):
        raw[i, : f.raw.size] = f.raw
    cols = {k: np.array([getattr(f, k) for f in frames], np.int64).reshape(n) for k in BATCH_INT}
    for k in ("agc_gain", "fft_gain"):
        cols[k] = np.array([np.nan if getattr(f, k) is None else getattr(f, k) for f in frames], np.float64)
    cols["host_time"] = np.array([f.host_time for f in frames], np.float64).reshape(n)
    cols["first_word_invalid"] = np.array([f.first_word_invalid for f in frames], bool).reshape(n)
    cols["compensated"] = np.array([f.compensated for f in frames], bool).reshape(n)
    cols["wall_clock"] = np.zeros(n, bool) if wall_clock is None else np.array(wall_clock, bool).reshape(n)
    cols["csi"] = np.array([f.csi for f in frames], np.complex64).reshape(n, N_LLTF)
    cols["raw"], cols["raw_len"] = raw, np.array([f.raw.size for f in frames], np.int64).reshape(n)
    cols["fmt"] = np.array([f.fmt for f in frames], object).reshape(n)
    cols["mac"] = np.array([f.mac for f in frames], object).reshape(n)
    keys = {k for f in frames for k in f.extra}
    cols["extra"] = {k: _extra_column([f.extra.get(k) for f in frames], k) for k in keys}
    return cols


def _extra_column(values: list, key: str) -> np.ndarray:
    if key in STRING_COLUMNS:
        return np.array(values, dtype=object)
    return np.array([np.nan if v is None else v for v in values], dtype=np.float64)


def concat(parts: list[tuple[np.ndarray, dict]]) -> CsiBatch:
    """One batch from (input line index per row, columns) parts, rows in input order."""
    if not parts:
        return CsiBatch(**columns_from_frames([]))
    order = np.concatenate([o for o, _ in parts])
    width = max(c["raw"].shape[1] for _, c in parts)
    merged = {}
    for key in parts[0][1]:
        if key == "extra":
            continue
        if key == "csi":
            merged[key] = _csi(parts)
            continue
        arrays = [c[key] for _, c in parts]
        if key == "raw" and any(a.shape[1] != width for a in arrays):
            arrays = [np.pad(a, ((0, 0), (0, width - a.shape[1]))) for a in arrays]
        merged[key] = np.concatenate(arrays) if len(arrays) > 1 else arrays[0]
    keys = sorted({k for _, c in parts for k in c["extra"]})
    merged["extra"] = {}
    for k in keys:
        fill = None if k in STRING_COLUMNS else np.nan
        merged["extra"][k] = np.concatenate([
            c["extra"][k] if k in c["extra"] else np.full(len(o), fill, dtype=object if fill is None else np.float64)
            for o, c in parts
        ])
    if len(parts) > 1 and (np.diff(order) < 0).any():
        idx = np.argsort(order, kind="stable")
        merged = {k: v[idx] for k, v in merged.items() if k != "extra"} | {
            "extra": {k: v[idx] for k, v in merged["extra"].items()}
        }
    return CsiBatch(**merged)


def _csi(parts: list[tuple[np.ndarray, dict]]) -> np.ndarray:
    """The joined CSI column; a block's `PendingCsi` is decoded from its raw values straight into it."""
    if len(parts) == 1 and not isinstance(parts[0][1]["csi"], PendingCsi):
        return parts[0][1]["csi"]
    out = np.empty((sum(len(o) for o, _ in parts), N_LLTF), np.complex64)
    pos = 0
    for o, c in parts:
        csi, end = c["csi"], pos + len(o)
        if isinstance(csi, PendingCsi):
            csi.fill(c["raw"], out[pos:end])
        else:
            out[pos:end] = csi
        pos = end
    return out
