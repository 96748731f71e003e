"""Importers: outside data -> CiUAV recordings, so the same train / evaluate commands run on it.

- `import_npy` (here): the authors' published format (docs/paper.md#the-authors-code-and-data):
  `*_data.npy` (N, 3, 51) float64
  amplitudes of int8 IQ and `*_label.npy` (N, 3, 3). A recording stores raw int8 IQ, so each amplitude a is
  turned back into an int8 pair (I, Q) with I^2 + Q^2 = round(a^2) (nearest representable magnitude when no
  pair has exactly that sum); the amplitude round-trips, the phase is lost (set to the smallest angle of
  such a pair in the first quadrant: I >= Q >= 0, 128 only as -128). The 51 values are taken as LLTF
  subcarriers -26..-1, +1..+25 (the authors drop one edge subcarrier; which one is not documented, we
  assume +26); +26 is stored as 0 and meta says `valid_subcarriers: 51`. No gains (agc/fft null): DAC is
  off for such runs.
- `imported_summary`: frames per point and sensor of any run (the CLI's summary line).

Raw esp-csi / esp-radar / ESP32-CSI-Tool logs are imported by `import_esp.py` (`import_esp_csi`,
`import_session`). Both synthesize the run's Grid from the positions (`import_grid.py`).
"""

from __future__ import annotations

import logging
from functools import cache
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from collector.csi.frame import N_LLTF, CsiFrame
from collector.recording import META_NAME, RecordingError, RunWriter, capture_path
from localization.import_grid import (
    DEFAULT_RATE_HZ,
    QUANTUM,
    ImporterError,
    pose_labels,
    position_key,
    sensors_meta,
    synthesize_grid,
    targets_by_position,
)

log = logging.getLogger(__name__)

NPY_FMT, NPY_VALUES = "authors-npy", 51
PHASE_NOTE = ("phase lost: amplitudes only; (I, Q) chosen with I >= Q >= 0 (-128 for 128) and "
              "I^2 + Q^2 = round(amplitude^2)")
SUBCARRIER_NOTE = "51 values -> LLTF -26..-1, +1..+25 (assumed); +26 stored as 0"


# ---------------------------------------------------------------------------------------------- amplitude -> IQ

@cache
def _magnitude_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every int8 magnitude sqrt(I^2 + Q^2), sorted, with the (I, Q) pair of smallest phase giving it."""
    i, q = np.meshgrid(np.arange(129), np.arange(129), indexing="ij")  # |I|, |Q| up to 128 (int8 -128)
    keep = q <= i
    i, q = i[keep], q[keep]
    n = i * i + q * q
    order = np.lexsort((-i, n))  # per sum, the largest I (smallest angle) first
    n, i, q = n[order], i[order], q[order]
    first = np.r_[True, n[1:] != n[:-1]]
    signed = lambda v: np.where(v == 128, -128, v).astype(np.int8)  # noqa: E731  (128 only as -128)
    return np.sqrt(n[first].astype(np.float64)), signed(i[first]), signed(q[first])


def iq_from_amplitude(amplitude: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(I, Q) int8 arrays whose magnitude is the representable one nearest to `amplitude`, and the max error."""
    a = np.asarray(amplitude, dtype=np.float64)
    mags, re, im = _magnitude_table()
    hi = np.clip(np.searchsorted(mags, a), 1, len(mags) - 1)
    pick = np.where(np.abs(mags[hi - 1] - a) <= np.abs(mags[hi] - a), hi - 1, hi)
    err = float(np.abs(mags[pick] - a).max()) if a.size else 0.0
    return re[pick], im[pick], err


def lltf_raw(real: np.ndarray, imag: np.ndarray) -> np.ndarray:
    """(N, 52) int8 real / imag in frequency order -> (N, 104) raw bytes, pairs imaginary first."""
    raw = np.empty((real.shape[0], 2 * N_LLTF), np.int8)
    raw[:, 0::2], raw[:, 1::2] = imag, real
    return raw


# ---------------------------------------------------------------------------------------------- authors' npy

def _load(path: Path, shape_tail: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.load(Path(path), allow_pickle=False)
    except FileNotFoundError:
        raise ImporterError(f"{path}: file not found") from None
    except (OSError, ValueError) as e:
        raise ImporterError(f"{path}: not a readable .npy file: {e}") from None
    if not isinstance(a, np.ndarray) or a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        raise ImporterError(f"{path}: shape must be (N, {', '.join(map(str, shape_tail))}) (got {a.shape})")
    if a.dtype.kind not in "iuf":
        raise ImporterError(f"{path}: must hold numbers (got dtype {a.dtype})")
    bad = ~np.isfinite(a)
    if bad.any():
        raise ImporterError(f"{path}: {int(bad.sum())} NaN/inf values (first at index "
                            f"{tuple(int(i) for i in np.argwhere(bad)[0])})")
    return a.astype(np.float64)


def import_npy(data: Path, labels: Path, out: Path, session: int = 0, rate_hz: float = DEFAULT_RATE_HZ) -> Path:
    """Authors' (N, 3, 51) amplitudes + (N, 3, 3) labels -> a new run folder `out`; returns it."""
    amp, lab = _load(data, (3, NPY_VALUES)), _load(labels, (3, 3))
    if len(amp) != len(lab):
        raise ImporterError(f"{data} has {len(amp)} samples but {labels} has {len(lab)}")
    if not len(amp):
        raise ImporterError(f"{data}: no samples")
    if amp.min() < 0 or amp.max() > _magnitude_table()[0][-1]:
        raise ImporterError(f"{data}: amplitudes must lie in 0..{_magnitude_table()[0][-1]:.1f} "
                            f"(got {amp.min():g}..{amp.max():g})")
    if not rate_hz > 0:
        raise ImporterError(f"rate_hz must be > 0 (got {rate_hz})")
    spread = np.abs(lab - lab[:, :1]).max(axis=(1, 2))
    if (spread > QUANTUM).any():
        k = int(np.argmax(spread))
        raise ImporterError(f"{labels}: sample {k} has different positions per sensor ({lab[k].tolist()})")
    pos = lab[:, 0]
    keys, point_of = np.unique(np.round(pos / QUANTUM).astype(np.int64), axis=0, return_inverse=True)
    point_of = point_of.ravel()
    n, s_count = len(amp), amp.shape[1]
    grid = synthesize_grid(keys * QUANTUM, f"imported-{Path(data).stem}", range(1, s_count + 1), rate_hz,
                           int(np.bincount(point_of).max()), str(labels))
    by_pos = targets_by_position(grid)

    full = np.zeros((n, s_count, N_LLTF))
    full[:, :, :NPY_VALUES] = amp  # +26 (index 51) stays 0
    re, im, err = iq_from_amplitude(full)
    raw = lltf_raw(re.reshape(-1, N_LLTF), im.reshape(-1, N_LLTF)).reshape(n, s_count, -1)
    csi = (re.astype(np.float32) + 1j * im.astype(np.float32)).astype(np.complex64)
    info = {"kind": NPY_FMT, "data": str(data), "labels": str(labels), "samples": n, "valid_subcarriers": NPY_VALUES,
            "subcarrier_map": SUBCARRIER_NOTE, "phase": PHASE_NOTE, "max_amplitude_error": err,
            "sensor_positions_known": False, "rate_hz": rate_hz}
    out = Path(out)
    writer = RunWriter.create(out.parent, grid, session=session, seed=None, drone="none (imported)",
                              sensors_meta=sensors_meta(grid), name=out.name,
                              notes=f"imported from {Path(data).name}; valid_subcarriers: {NPY_VALUES}; "
                                    f"{SUBCARRIER_NOTE}; {PHASE_NOTE}; no gains (DAC off)")
    writer.update(importer=info)
    for p, key in enumerate(keys):
        samples = np.flatnonzero(point_of == p)
        frames = [CsiFrame(sensor_id=s + 1, seq=int(k), host_time=k / rate_hz, timestamp=round(k / rate_hz * 1e6),
                           rssi=0, noise_floor=0, agc_gain=None, fft_gain=None, channel=0, secondary_channel=0, cwb=0,
                           first_word_invalid=False, csi=csi[k, s], raw=raw[k, s], fmt=NPY_FMT)
                  for k in samples for s in range(s_count)]
        xyz = lab[samples].reshape(-1, 3)  # same order as frames: sample-major, sensor-minor
        writer.write_capture(by_pos[position_key(key * QUANTUM)], frames, pose_labels(xyz))
    writer.set_status("complete", importer=NPY_FMT)
    log.info("imported %d samples at %d points from %s into %s (max amplitude error %.3g)",
             n, len(keys), data, out, err)
    return out


def imported_summary(run_dir: Path) -> dict[int, dict[int, int]]:
    """Frames per (point, sensor) of a run, for checks and the CLI: {point_id: {sensor_id: count}}.
    Reads two columns of each capture (no CSI decode), single-threaded (no Arrow pool left at exit)."""
    import json

    run_dir = Path(run_dir)
    try:
        done = json.loads((run_dir / META_NAME).read_text())["progress"]["done"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RecordingError(run_dir / META_NAME, "progress.done", f"unreadable: {e}") from None
    out: dict[int, dict[int, int]] = {}
    for pid in done:
        sensors = pq.read_table(capture_path(run_dir, pid), columns=["sensor_id"], use_threads=False)
        ids, counts = np.unique(sensors.column("sensor_id").to_numpy(), return_counts=True)
        out[int(pid)] = {int(s): int(c) for s, c in zip(ids, counts, strict=True)}
    return out


