"""One raw CSI log read block by block and staged on disk, so an import holds one block in memory, never a file.

`stage_log` parses a file with the batch parser (`parse_stream`, blocks of `block_bytes` of text), keeps per
frame the few numbers and the raw bytes a recording stores, and appends them as row groups to a parquet file
in a scratch folder. What an import needs of the whole file is summed up on the way: its frame count, whether
every line carried the host's wall clock, the rate its microsecond timestamps give, its channels. A point's
capture is then written from the staged rows chunk by chunk (`StagedLog.chunks`, `frames_of`) once the
point's rate, which fixes each frame's host_time, is known: that needs the whole file, hence the staging.
"""

from __future__ import annotations

import os
import tempfile
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from collector.csi.batch import CsiBatch
from collector.csi.blocks import BLOCK_BYTES
from collector.csi.frame import N_LLTF, CsiFrame
from collector.csi.layout import decode_lltf, raw_kind
from collector.csi.parse import ParseStats, parse_stream
from localization.import_grid import ImporterError

_INTS = ("seq", "timestamp", "rssi", "noise_floor", "channel", "secondary_channel", "cwb", "rate", "sig_mode", "mcs")
STAGED_SCHEMA = pa.schema(
    [(k, pa.int64()) for k in _INTS]
    + [("agc_gain", pa.float64()), ("fft_gain", pa.float64()), ("first_word_invalid", pa.bool_()),
       ("compensated", pa.bool_()), ("fmt", pa.string()), ("mac", pa.string()), ("host_time", pa.float64()),
       ("raw", pa.binary())])
_NO_CSI = np.full(N_LLTF, np.nan, np.complex64)  # a recording stores the raw bytes; frames here carry no csi
_NO_CSI.flags.writeable = False


def rate_from_timestamps(timestamps: np.ndarray) -> float | None:
    """Mean frame rate (Hz) if the timestamps look like a non-decreasing microsecond clock, else None."""
    clock = Clock()
    clock.add(np.asarray(timestamps))
    return clock.rate()


@dataclass
class Clock:
    """A file's microsecond timestamps summed up block by block: count, first, last, never going back."""

    n: int = 0
    first: float = 0.0
    last: float = 0.0
    ordered: bool = True

    def add(self, timestamps: np.ndarray) -> None:
        t = np.asarray(timestamps, dtype=np.float64)
        if not len(t):
            return
        if (self.n and t[0] < self.last) or (np.diff(t) < 0).any():
            self.ordered = False
        self.first = self.first if self.n else float(t[0])
        self.last, self.n = float(t[-1]), self.n + len(t)

    def rate(self) -> float | None:
        if self.n < 2 or not self.ordered or self.last <= self.first:
            return None
        rate = (self.n - 1) * 1e6 / (self.last - self.first)
        return float(rate) if 1.0 <= rate <= 1000.0 else None


@dataclass
class StagedLog:
    """One log file read and staged: its summary, and its frames' recordable fields in `staged` (parquet)."""

    path: Path
    sensor: int
    staged: Path
    frames: int = 0
    rebuilt: int = 0  # frames whose raw bytes were rebuilt from the parsed CSI
    stats: ParseStats = field(default_factory=ParseStats)
    wall_clock: bool = True  # every frame's host_time is the line's own wall clock (Espressif's desktop tool)
    clock: Clock = field(default_factory=Clock)
    channels: Counter = field(default_factory=Counter)

    def __len__(self) -> int:
        return self.frames

    @property
    def file_rate_hz(self) -> float | None:
        return self.clock.rate()

    def chunks(self, rows: int) -> Iterator[tuple[int, pa.RecordBatch]]:
        """(index of its first frame in the file, batch of at most `rows` staged frames), in file order."""
        start = 0
        with pq.ParquetFile(self.staged) as f:
            for batch in f.iter_batches(batch_size=rows, use_threads=False):
                yield start, batch
                start += batch.num_rows


def _recordable(batch: CsiBatch) -> tuple[pa.Array, int]:
    """Per frame the raw bytes to store: as printed where the recording decodes them to the parser's CSI, else
    the 52 LLTF pairs rebuilt from the parsed CSI (C5/C6 buffers, older esp-radar order). Also the count rebuilt."""
    lengths = np.asarray(batch.raw_len, dtype=np.int64)
    kind = raw_kind(lengths, batch.secondary_channel)
    ok = kind >= 0
    rows = np.flatnonzero(ok)
    if len(rows):
        offsets = np.r_[0, np.cumsum(lengths[rows])]
        values = np.concatenate([batch.raw[i, :lengths[i]] for i in rows])
        decoded = decode_lltf(values, offsets, batch.secondary_channel[rows], batch.first_word_invalid[rows])
        want = batch.csi[rows]
        same = ((decoded == want) | (np.isnan(decoded) & np.isnan(want))).all(axis=1)
        ok[rows[~same]] = False
    csi = np.nan_to_num(batch.csi.astype(np.complex128), nan=0.0)
    rebuilt = np.empty((len(batch), 2 * N_LLTF), np.int8)
    rebuilt[:, 0::2], rebuilt[:, 1::2] = csi.imag.astype(np.int8), csi.real.astype(np.int8)
    raws = [batch.raw[i, :lengths[i]] if ok[i] else rebuilt[i] for i in range(len(batch))]
    return pa.array([r.tobytes() for r in raws], pa.binary()), int((~ok).sum())


def _staged_table(batch: CsiBatch, raw: pa.Array) -> pa.Table:
    cols = {k: getattr(batch, k) for k in STAGED_SCHEMA.names if k != "raw"}
    cols["fmt"], cols["mac"] = cols["fmt"].tolist(), cols["mac"].tolist()
    arrays = [pa.array(cols[k], STAGED_SCHEMA.field(k).type) for k in STAGED_SCHEMA.names if k != "raw"]
    return pa.Table.from_arrays([*arrays, raw], schema=STAGED_SCHEMA)


def stage_log(path: Path, sensor: int, folder: Path, block_bytes: int = BLOCK_BYTES) -> StagedLog:
    """Parse one log file block by block into `folder`; an ImporterError names the file when nothing in it
    is usable."""
    path = Path(path)
    fd, name = tempfile.mkstemp(prefix=f"s{sensor}_", suffix=".parquet", dir=folder)
    os.close(fd)
    staged = Path(name)
    slog = StagedLog(path, sensor, staged)
    try:
        with open(path, "rb") as f, pq.ParquetWriter(staged, STAGED_SCHEMA, compression="none") as out:
            for batch, st in parse_stream(f, sensor_id=sensor, block_bytes=block_bytes):
                slog.stats.add(st)
                if not len(batch):
                    continue
                raw, rebuilt = _recordable(batch)
                out.write_table(_staged_table(batch, raw))
                slog.frames += len(batch)
                slog.rebuilt += rebuilt
                slog.wall_clock &= bool(batch.wall_clock.all())
                slog.clock.add(batch.timestamp)
                slog.channels.update(batch.channel.tolist())
    except FileNotFoundError:
        raise ImporterError(f"{path}: file not found") from None
    except OSError as e:
        raise ImporterError(f"{path}: cannot read: {e}") from None
    slog.wall_clock &= slog.frames > 0
    if not slog.frames:
        stats = slog.stats
        counts = ", ".join(f"{f.name} {getattr(stats, f.name)}" for f in fields(stats)
                           if isinstance(getattr(stats, f.name), int) and getattr(stats, f.name))
        first = f"; first: {stats.first_problem}" if stats.first_problem else ""
        raise ImporterError(f"{path}: no usable CSI lines ({counts or 'empty file'}){first}")
    return slog


def frames_of(batch: pa.RecordBatch, sensor: int, host_time: np.ndarray) -> list[CsiFrame]:
    """CsiFrames (raw bytes, no csi) of staged rows, at the host times given."""
    c = batch.to_pydict()
    gain = lambda v: None if v != v else int(v)  # noqa: E731  (NaN: the format has no gains)
    return [CsiFrame(sensor_id=sensor, seq=c["seq"][i], host_time=t, timestamp=c["timestamp"][i], rssi=c["rssi"][i],
                     noise_floor=c["noise_floor"][i], agc_gain=gain(c["agc_gain"][i]), fft_gain=gain(c["fft_gain"][i]),
                     channel=c["channel"][i], secondary_channel=c["secondary_channel"][i], cwb=c["cwb"][i],
                     first_word_invalid=c["first_word_invalid"][i], csi=_NO_CSI,
                     raw=np.frombuffer(c["raw"][i], np.int8), fmt=c["fmt"][i], compensated=c["compensated"][i],
                     mac=c["mac"][i], rate=c["rate"][i], sig_mode=c["sig_mode"][i], mcs=c["mcs"][i])
            for i, t in enumerate(np.asarray(host_time, dtype=np.float64).tolist())]
