"""CSI amplitude clean-up before learning: gain compensation (DAC), Hampel filtering, bad frames.

Pure numpy, vectorised over frames. Streams are one sensor's frames in time order: amplitude
(T, f), agc_gain (T,) in 1 dB steps, fft_gain (T,) in 0.25 dB steps (docs/csi-formats.md#gains).

Scaling of the absolute (paper) form: amplitude / 10^(gain_dB/20) is tiny (a typical S3 gain of
~44 dB gives ~1e-2 of the raw 0..36 range). We multiply by the fixed constant 10^(44/20), i.e.
express amplitudes relative to a fixed nominal gain `ABSOLUTE_REFERENCE_DB` = 44 dB (agc ~57,
fft ~-52, docs/csi-formats.md#gains). A constant keeps sessions comparable (the point of the absolute
form), keeps values in the raw int8 amplitude range so "off" and "absolute" feed models and kNN the
same magnitudes, and stays linear like the paper (dB would change the noise distribution and blow
up near-zero amplitudes).
"""

from __future__ import annotations

import inspect
import math
import warnings
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

DAC_MODES = ("absolute", "baseline", "off")
ABSOLUTE_REFERENCE_DB = 44.0  # fixed nominal gain the absolute form is expressed against
BASELINE_PACKETS = 50  # esp_csi_gain_ctrl: baseline = median of the first 50 packets
MAD_SCALE = 1.4826  # MAD -> standard deviation for Gaussian data
_CHUNK_ELEMENTS = 4_000_000  # bound the sliding-window memory (elements per chunk of windows)


def gain_db(agc_gain: np.ndarray | float, fft_gain: np.ndarray | float) -> np.ndarray:
    """Total receive gain in dB: agc (1 dB steps) + fft (0.25 dB steps)."""
    return np.asarray(agc_gain, dtype=np.float64) + np.asarray(fft_gain, dtype=np.float64) / 4.0


def gain_baseline(agc_gain: np.ndarray, fft_gain: np.ndarray, packets: int = BASELINE_PACKETS) -> tuple[float, float]:
    """(agc_base, fft_base): medians of the first `packets` frames with gains (esp_csi_gain_ctrl)."""
    agc = np.asarray(agc_gain, dtype=np.float64)
    fft = np.asarray(fft_gain, dtype=np.float64)
    valid = np.isfinite(agc) & np.isfinite(fft)
    if not valid.any():
        raise ValueError("gain_baseline: no frame has both agc_gain and fft_gain")
    first = np.flatnonzero(valid)[:packets]
    return float(np.median(agc[first])), float(np.median(fft[first]))


def compensate(
    amplitude: np.ndarray,
    agc_gain: np.ndarray | None,
    fft_gain: np.ndarray | None,
    mode: str = "absolute",
    baseline: tuple[float, float] | None = None,
    compensated_on_sensor: bool = False,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Undo the per-packet AGC: amplitude (T, f), gains (T,). Returns (amplitude, info).

    "absolute": amplitude * 10^((ABSOLUTE_REFERENCE_DB - gain_dB)/20) (the paper, scaled, see module doc).
    "baseline": amplitude * 10^(-((agc - agc_base) + (fft - fft_base)/4)/20) (Espressif), baseline given
    or taken from these frames. "off": unchanged. No-op (info["applied"] False, with a reason) when the
    sensor already compensated or no frame has gains. Frames whose own gains are NaN while others have
    them come back NaN (scale unknown; `frame_outliers` drops them) and are counted in info.
    """
    if mode not in DAC_MODES:
        raise ValueError(f"compensate: mode must be one of {DAC_MODES}, got {mode!r}")
    amp = np.asarray(amplitude, dtype=np.float64)
    info: dict[str, Any] = {"mode": mode, "applied": False, "reason": "", "baseline": None,
                            "reference_db": None, "n_missing_gain": 0}
    if mode == "off":
        info["reason"] = "mode off"
        return amp.copy(), info
    if compensated_on_sensor:
        info["reason"] = "compensated on the sensor"
        return amp.copy(), info
    if agc_gain is None or fft_gain is None:
        info["reason"] = "no gains in this recording"
        return amp.copy(), info
    agc = np.asarray(agc_gain, dtype=np.float64)
    fft = np.asarray(fft_gain, dtype=np.float64)
    if agc.shape != amp.shape[:-1] or fft.shape != amp.shape[:-1]:
        raise ValueError(f"compensate: gains must have shape {amp.shape[:-1]} (amplitude {amp.shape}), "
                         f"got agc_gain {agc.shape}, fft_gain {fft.shape}")
    missing = ~(np.isfinite(agc) & np.isfinite(fft))
    if missing.all():
        info["reason"] = "gains missing (NaN) in every frame"
        return amp.copy(), info
    if mode == "absolute":
        factor_db = ABSOLUTE_REFERENCE_DB - gain_db(agc, fft)
        info["reference_db"] = ABSOLUTE_REFERENCE_DB
    else:
        agc_base, fft_base = baseline if baseline is not None else gain_baseline(agc, fft)
        factor_db = -((agc - agc_base) + (fft - fft_base) / 4.0)
        info["baseline"] = (float(agc_base), float(fft_base))
    out = amp * (10.0 ** (factor_db / 20.0))[..., None]  # NaN gains give NaN frames
    info.update(applied=True, reason="compensated", n_missing_gain=int(missing.sum()))
    return out, info


def _windows(x: np.ndarray, window: int, causal: bool) -> np.ndarray:
    """(T, C) -> (T, C, 2*window+1) windows, NaN-padded past the ends (centred, or past-only if causal)."""
    width = 2 * window + 1
    before, after = (width - 1, 0) if causal else (window, window)
    padded = np.pad(x, ((before, after), (0, 0)), constant_values=np.nan)
    return sliding_window_view(padded, width, axis=0)


def _median(w: np.ndarray) -> np.ndarray:
    """Median over the last axis ignoring NaN (all-NaN windows give NaN).

    np.nanmedian goes through masked arrays and was 80 % of a dataset build; a sort (NaN sorts last) and
    picking the middle of each window's valid count is the same median, vectorised.
    """
    nan = np.isnan(w)
    if not nan.any():
        return np.median(w, axis=-1)
    ordered = np.sort(w, axis=-1)
    n = w.shape[-1] - nan.sum(axis=-1)
    lo = np.maximum((n - 1) // 2, 0)[..., None]
    hi = np.maximum(n // 2, 0)[..., None]
    return 0.5 * (np.take_along_axis(ordered, lo, -1) + np.take_along_axis(ordered, hi, -1))[..., 0]


def hampel(
    x: np.ndarray, window: int = 5, n_sigmas: float = 3.0, causal: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Hampel filter over TIME (axis 0), independently per subcarrier (and sensor).

    x: (T, f) or (T, S, f). `window` is the half-width k: the centred window is [t-k, t+k]; the
    causal one is [t-2k, t] (same length, no future samples, for live use). Windows are truncated at
    the ends. A sample is an outlier if |x - median| > n_sigmas * 1.4826 * MAD of its window; it is
    replaced by that median. NaN samples stay NaN and are ignored by the statistics.
    Returns (filtered, outlier_mask), both shaped like x.
    """
    if not isinstance(window, int | np.integer) or window < 1:
        raise ValueError(f"hampel: window (half-width) must be an int >= 1, got {window!r}")
    if n_sigmas <= 0:
        raise ValueError(f"hampel: n_sigmas must be > 0, got {n_sigmas!r}")
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim not in (1, 2, 3):
        raise ValueError(f"hampel: x must be (T,), (T, f) or (T, S, f), got shape {arr.shape}")
    flat = arr.reshape(arr.shape[0], -1)
    filtered = flat.copy()
    outliers = np.zeros(flat.shape, dtype=bool)
    rows = max(1, _CHUNK_ELEMENTS // max(1, flat.shape[1] * (2 * window + 1)))
    for start in range(0, flat.shape[0], rows):  # chunks of frames, only to bound memory
        stop = min(flat.shape[0], start + rows)
        lo = max(0, start - 2 * window)
        hi = min(flat.shape[0], stop + window)
        w = _windows(flat[lo:hi], window, causal)[start - lo: stop - lo]  # context from lo..hi, no false edges
        med = _median(w)
        mad = _median(np.abs(w - med[..., None]))
        seg = flat[start:stop]
        with np.errstate(invalid="ignore"):
            bad = np.abs(seg - med) > n_sigmas * MAD_SCALE * mad
        bad &= np.isfinite(seg)
        filtered[start:stop][bad] = med[bad]
        outliers[start:stop] = bad
    return filtered.reshape(arr.shape), outliers.reshape(arr.shape)


def _local_outliers(v: np.ndarray, window: int, n_sigmas: float, min_ratio: float, causal: bool) -> np.ndarray:
    """Frames whose log value is far from the running median: > n_sigmas robust sigmas AND > log(min_ratio)."""
    w = _windows(v[:, None], window, causal)[:, 0, :]
    med = _median(w)
    mad = _median(np.abs(w - med[:, None]))
    with np.errstate(invalid="ignore"):
        return np.abs(v - med) > np.maximum(n_sigmas * MAD_SCALE * mad, np.log(min_ratio))


def frame_outlier_flags(
    amplitude: np.ndarray,
    raw: np.ndarray | None = None,
    clip_fraction: np.ndarray | None = None,
    window: int = 25,
    n_sigmas: float = 4.0,
    min_energy_ratio: float = 1.5,
    max_clip_fraction: float = 0.05,
    max_nan_fraction: float = 0.1,
    causal: bool = False,
) -> dict[str, np.ndarray]:
    """Why each frame of amplitude (T, f) is bad: {"burst", "clipped", "invalid"}, each bool (T,).

    burst: frame energy (sum of squares) off its running median (half-width `window`) by more than
    n_sigmas robust sigmas of log energy and by at least `min_energy_ratio` (so a steady stream with a
    tiny MAD does not flag ordinary noise). clipped: more than `max_clip_fraction` of the frame's int8
    values at +-127/-128, from `raw` (T, n) int8 or a precomputed `clip_fraction` (T,). invalid: more
    than `max_nan_fraction` of the amplitudes NaN (first_word_invalid, missing gains).
    """
    amp = np.asarray(amplitude, dtype=np.float64)
    if amp.ndim != 2:
        raise ValueError(f"frame_outlier_flags: amplitude must be (T, f), got shape {amp.shape}")
    T = amp.shape[0]
    nan_frac = np.isnan(amp).mean(axis=1) if amp.shape[1] else np.ones(T)
    invalid = nan_frac > max_nan_fraction
    if raw is not None:
        r = np.asarray(raw)
        if r.ndim != 2 or r.shape[0] != T:
            raise ValueError(f"frame_outlier_flags: raw must be (T={T}, n) int8 values, got shape {r.shape}")
        clip_fraction = ((r >= 127) | (r <= -127)).mean(axis=1)
    if clip_fraction is not None:
        cf = np.asarray(clip_fraction, dtype=np.float64)
        if cf.shape != (T,):
            raise ValueError(f"frame_outlier_flags: clip_fraction must have shape ({T},), got {cf.shape}")
        clipped = cf > max_clip_fraction
    else:
        clipped = np.zeros(T, dtype=bool)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN frames: NaN energy, flagged invalid
        log_energy = np.log(np.nanmean(amp**2, axis=1) + 1e-12) if T else np.zeros(0)
    log_energy[invalid] = np.nan  # bad frames do not drag the running median
    burst = _local_outliers(log_energy, window, n_sigmas, min_energy_ratio, causal) & ~invalid
    return {"burst": burst, "clipped": clipped, "invalid": invalid}


def frame_outliers(amplitude: np.ndarray, **kwargs: Any) -> np.ndarray:
    """Bool (T,) True where a frame is a burst, clipped or invalid (see `frame_outlier_flags`)."""
    flags = frame_outlier_flags(amplitude, **kwargs)
    return flags["burst"] | flags["clipped"] | flags["invalid"]


def fill_missing(amplitude: np.ndarray) -> np.ndarray:
    """Replace NaN amplitudes (T, f): by the subcarrier's median over the stream, or if the subcarrier is
    NaN throughout, by the nearest subcarrier that has values; an all-NaN stream becomes zeros."""
    amp = np.array(amplitude, dtype=np.float64)
    nan = np.isnan(amp)
    if not nan.any():
        return amp
    valid_cols = ~nan.all(axis=0)
    if not valid_cols.any():
        return np.zeros_like(amp)
    col_med = np.zeros(amp.shape[1])
    col_med[valid_cols] = np.nanmedian(amp[:, valid_cols], axis=0)
    good = np.flatnonzero(valid_cols)
    nearest = good[np.abs(np.arange(amp.shape[1])[:, None] - good[None, :]).argmin(axis=1)]
    all_nan_cols = ~valid_cols
    amp[:, all_nan_cols] = amp[:, nearest[all_nan_cols]]
    nan = np.isnan(amp)
    amp[nan] = np.broadcast_to(col_med[nearest], amp.shape)[nan]
    return amp


@dataclass(frozen=True)
class Preprocess:
    """Switchable clean-up steps (the ablation: none / DAC / Hampel / both)."""

    dac: str = "absolute"  # one of DAC_MODES
    hampel: bool = True
    window: int = 5  # Hampel half-width in frames (50 Hz: +-0.1 s)
    n_sigmas: float = 3.0
    frame_outliers: bool = True
    causal: bool = False  # live use: past samples only

    def __post_init__(self) -> None:
        if self.dac not in DAC_MODES:
            raise ValueError(f"Preprocess.dac must be one of {DAC_MODES}, got {self.dac!r}")

    @classmethod
    def ablation(cls, name: str) -> Preprocess:
        """The paper's ablation settings: "none", "dac", "hampel", "both".

        The paper's second stage is "Hampel filtering and outlier handling" (docs/paper.md#the-system), so the
        "hampel" arm switches both on together (Hampel over time and whole-frame outliers) and "none" / "dac"
        keep every frame as received.
        """
        table = {"none": ("off", False), "dac": ("absolute", False),
                 "hampel": ("off", True), "both": ("absolute", True)}
        if name not in table:
            raise ValueError(f"Preprocess.ablation: name must be one of {sorted(table)}, got {name!r}")
        dac, clean = table[name]
        return cls(dac=dac, hampel=clean, frame_outliers=clean)


def preprocess_stream(
    amp: np.ndarray,
    agc: np.ndarray | None,
    fft: np.ndarray | None,
    settings: Preprocess = Preprocess(),  # noqa: B008 (frozen dataclass, safe default)
    compensated_on_sensor: bool = False,
    raw: np.ndarray | None = None,
    baseline: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """One sensor's stream amp (T, f) -> (amp_clean (T, f) without NaN, keep_mask (T,), info).

    Order: DAC, then whole-frame outliers (on compensated energy, where interference bursts show; AGC
    hides them before), NaN fill, then Hampel over the kept frames only so dropped frames never enter
    a median. Dropped frames stay in amp_clean (compensated, unfiltered) but keep_mask is False.
    """
    a = np.asarray(amp, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"preprocess_stream: amp must be (T, f), got shape {a.shape}")
    out, dac_info = compensate(a, agc, fft, settings.dac, baseline, compensated_on_sensor)
    info: dict[str, Any] = {"dac": dac_info, "n_frames": a.shape[0]}
    if settings.frame_outliers:
        flags = frame_outlier_flags(out, raw=raw, causal=settings.causal)
        keep = ~(flags["burst"] | flags["clipped"] | flags["invalid"])
        info["frames_dropped"] = {k: int(v.sum()) for k, v in flags.items()}
    else:
        keep = np.ones(a.shape[0], dtype=bool)
        info["frames_dropped"] = {}
    out = fill_missing(out)
    info["hampel_replaced"] = 0
    if settings.hampel and keep.any():
        filtered, mask = hampel(out[keep], settings.window, settings.n_sigmas, causal=settings.causal)
        out[keep] = filtered
        info["hampel_replaced"] = int(mask.sum())
    info["n_kept"] = int(keep.sum())
    return out, keep, info


_OUTLIER = {k: v.default for k, v in inspect.signature(frame_outlier_flags).parameters.items()
            if v.default is not inspect.Parameter.empty}  # the batch defaults, so live and training agree


class CausalCleaner:
    """`preprocess_stream(causal=True)` frame by frame, for live use: one sensor's clean-up state.

    Same maths, computed for the newest frame only (the batch functions evaluate every window of the
    stream, and NaN-padded windows take numpy's slow nanmedian path): DAC (baseline: median of the first
    BASELINE_PACKETS frames seen so far), the "invalid" and causal "burst" frame tests (no raw int8 here,
    as in training), NaN fill from the kept past, causal Hampel over the past 2k kept frames.
    """

    def __init__(self, pre: Preprocess, outlier_window: int = _OUTLIER["window"]):
        self.pre = pre
        self.log_energy: deque[float] = deque(maxlen=2 * outlier_window + 1)
        self.kept: deque[np.ndarray] = deque(maxlen=2 * pre.window + 1)
        self.gains: list[tuple[float, float]] = []

    def _is_outlier(self, row: np.ndarray) -> bool:
        nan = np.isnan(row)
        invalid = bool(nan.mean() > _OUTLIER["max_nan_fraction"])
        self.log_energy.append(math.nan if invalid else math.log(float(np.mean(row[~nan] ** 2)) + 1e-12))
        if invalid:
            return True
        w = np.array(self.log_energy)
        w = w[np.isfinite(w)]
        med = np.median(w)
        mad = np.median(np.abs(w - med))
        limit = max(_OUTLIER["n_sigmas"] * MAD_SCALE * mad, math.log(_OUTLIER["min_energy_ratio"]))
        return bool(abs(w[-1] - med) > limit)

    def clean(self, amplitude: np.ndarray, agc_gain: float | None, fft_gain: float | None,
              compensated_on_sensor: bool = False) -> np.ndarray | None:
        """The cleaned amplitude row (f,) of the newest frame, or None when it is dropped as an outlier."""
        amp = np.asarray(amplitude, dtype=np.float64)[None, :]
        has_gains = agc_gain is not None and fft_gain is not None
        agc = np.array([agc_gain], float) if has_gains else None
        fft = np.array([fft_gain], float) if has_gains else None
        baseline = None
        if self.pre.dac == "baseline" and has_gains:
            if len(self.gains) < BASELINE_PACKETS:
                self.gains.append((agc_gain, fft_gain))
            g = np.array(self.gains)
            baseline = gain_baseline(g[:, 0], g[:, 1])
        row = compensate(amp, agc, fft, self.pre.dac, baseline, compensated_on_sensor)[0][0]
        if self.pre.frame_outliers and self._is_outlier(row):
            return None
        if np.isnan(row).any():
            row = fill_missing(np.vstack([*self.kept, row]))[-1]
        self.kept.append(row)
        if not self.pre.hampel:
            return row.copy()
        w = np.array(self.kept)  # past 2k kept frames and this one: hampel's causal window
        med = np.median(w, axis=0)
        mad = np.median(np.abs(w - med), axis=0)
        return np.where(np.abs(row - med) > self.pre.n_sigmas * MAD_SCALE * mad, med, row)
