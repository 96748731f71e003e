"""Receiver gain control and int8 quantisation, as an ESP32-S3 does them per packet.

Gain convention (the one thing every user of this module must agree on):

    raw_int8 ~= field_sqrt_mW * 10^((gain_db + adc_offset_db) / 20),   gain_db = agc_gain + fft_gain / 4

where `field` is the received complex field per subcarrier in sqrt(mW) (mean |field|^2 = received
power in mW). The loop picks gain_db per packet so the raw rms amplitude sits near `target_rms`,
whatever the path loss (all but a small residual, see `tracking`). Hence raw amplitudes hide the
path loss, and

    compensated = raw / 10^((agc_gain + fft_gain / 4) / 20)      (the paper's absolute DAC)

equals field * 10^(adc_offset_db / 20): proportional to the true |H|, up to quantisation and noise.
The reported gains are exactly the applied ones; loop lag and jitter move the raw level, never the
compensated one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

INT8_MIN, INT8_MAX = -128, 127


@dataclass(frozen=True)
class AgcSettings:
    target_rms: float = 14.0  # int8 units; real S3 data: per-frame mean amplitude ~13.4
    adc_offset_db: float = 37.2  # puts the total gain at 43 dB for -57 dBm (agc ~57, fft ~-56 as on a real S3)
    fft_nominal_db: float = -14.0  # the digital stage's usual share of the gain (fft_gain ~ -56)
    split_jitter_db: float = 0.9  # packet-to-packet wander of the analog/digital split (agc 55-59, fft -50..-62)
    measure_jitter_db: float = 0.15  # error of the preamble power estimate the loop acts on
    lag: float = 0.3  # weight of the previous packet's power in that estimate (loop lag)
    # Share of a power change (from reference_dbm) the loop takes out. Below 1 a little path loss stays in the
    # raw level: real S3 data's per-frame mean std is 0.9-1.0 across a room against 0.5 at one position.
    tracking: float = 0.97
    reference_dbm: float = -57.0
    agc_range: tuple[int, int] = (0, 100)
    rssi_jitter_db: float = 0.8

    def __post_init__(self) -> None:
        if not 0.0 <= self.lag < 1.0:
            raise ValueError(f"AgcSettings.lag must be in [0, 1), got {self.lag!r}")
        if self.target_rms <= 0 or self.target_rms > 90:
            raise ValueError(f"AgcSettings.target_rms must be in (0, 90], got {self.target_rms!r}")
        if not 0.0 <= self.tracking <= 1.0:
            raise ValueError(f"AgcSettings.tracking must be in [0, 1], got {self.tracking!r}")
        if not 0 <= self.agc_range[0] < self.agc_range[1] <= 255:
            raise ValueError(f"AgcSettings.agc_range must be 0 <= lo < hi <= 255, got {self.agc_range!r}")


@dataclass(frozen=True)
class Gains:
    agc_gain: np.ndarray  # uint8 (N,), 1 dB steps
    fft_gain: np.ndarray  # int8 (N,), 0.25 dB steps
    rssi: np.ndarray  # int8 (N,), dBm as printed
    last_power_dbm: float  # what the loop saw last: feed to the next call for continuity

    @property
    def gain_db(self) -> np.ndarray:
        return total_gain_db(self.agc_gain, self.fft_gain)


def total_gain_db(agc_gain: np.ndarray, fft_gain: np.ndarray) -> np.ndarray:
    return agc_gain.astype(np.float64) + fft_gain.astype(np.float64) / 4.0


def compensation(agc_gain: np.ndarray, fft_gain: np.ndarray) -> np.ndarray:
    """The paper's absolute DAC factor 1 / 10^((agc + fft/4) / 20), per packet."""
    return 10.0 ** (-total_gain_db(agc_gain, fft_gain) / 20.0)


def choose_gains(power_dbm: np.ndarray, rng: np.random.Generator, settings: AgcSettings,
                 previous_dbm: float | None = None) -> Gains:
    """Per-packet gains for packets (in time order) arriving with total power `power_dbm` (N,)."""
    power_dbm = np.asarray(power_dbm, dtype=np.float64)
    n = len(power_dbm)
    measured = power_dbm + settings.measure_jitter_db * rng.standard_normal(n)
    before = np.empty(n)
    if n:
        before[0] = measured[0] if previous_dbm is None else previous_dbm
        before[1:] = measured[:-1]
    estimate = (1.0 - settings.lag) * measured + settings.lag * before
    tracked = settings.reference_dbm + settings.tracking * (estimate - settings.reference_dbm)
    wanted = 20.0 * np.log10(settings.target_rms) - settings.adc_offset_db - tracked
    lo, hi = settings.agc_range
    analog = wanted - settings.fft_nominal_db + settings.split_jitter_db * rng.standard_normal(n)
    # np.minimum/np.maximum: the same values as np.clip without its Python wrapper (called per step and sensor)
    agc = np.minimum(np.maximum(np.rint(analog), lo), hi)
    fft = np.minimum(np.maximum(np.rint(4.0 * (wanted - agc)), INT8_MIN), INT8_MAX)
    rssi = np.minimum(np.maximum(np.rint(power_dbm + settings.rssi_jitter_db * rng.standard_normal(n)), -127), 0)
    last = float(measured[-1]) if n else (previous_dbm if previous_dbm is not None else float("nan"))
    return Gains(agc.astype(np.uint8), fft.astype(np.int8), rssi.astype(np.int8), last)


def quantise(field: np.ndarray, gain_db: np.ndarray, settings: AgcSettings) -> np.ndarray:
    """Scale the received field (N, 52) by the applied gain and round to int8 with clipping.

    Returns (N, 104) int8 in the printed order: per subcarrier imaginary first, then real.
    """
    scale = (10.0 ** ((gain_db + settings.adc_offset_db) / 20.0)).astype(np.float32)[:, None]
    scaled = field * scale
    raw = np.empty((len(field), 2 * field.shape[1]), dtype=np.float32)
    raw[:, 0::2] = scaled.imag
    raw[:, 1::2] = scaled.real
    np.rint(raw, out=raw)
    np.maximum(raw, INT8_MIN, out=raw)
    np.minimum(raw, INT8_MAX, out=raw)
    return raw.astype(np.int8)


def raw_to_complex(raw: np.ndarray) -> np.ndarray:
    """(N, 104) int8 imag-first pairs -> (N, 52) complex64 I + jQ."""
    raw = np.asarray(raw)
    out = np.empty((*raw.shape[:-1], raw.shape[-1] // 2), dtype=np.complex64)
    out.real = raw[..., 1::2]
    out.imag = raw[..., 0::2]
    return out
