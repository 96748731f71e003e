"""Growing an imported run's grid: RunWriter cannot replace a run's grid, so the run is rebuilt under the new
grid in a sibling folder and swapped in; every captured point is rewritten with its new point id, chunk by
chunk. A crash between the two folder renames is put right by `recover` on the next import."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from collector.csi.frame import N_LLTF, CsiFrame
from collector.grid import Grid
from collector.recording import META_NAME, RunWriter, capture_path
from localization.import_grid import pose_labels, position_key, sensors_meta, targets_by_position

CHUNK_ROWS = 8192  # frames of a capture in memory at a time while it is rewritten
_NO_CSI = np.zeros(N_LLTF, np.complex64)  # the recording keeps the raw bytes; these frames need no csi
_NO_CSI.flags.writeable = False


def point_chunks(run_dir: Path, pid: int, rows: int) -> Iterator[tuple[list[CsiFrame], np.ndarray]]:
    """Frames of one stored capture (raw as stored) and their pose labels (n, 3), `rows` frames at a time."""
    with pq.ParquetFile(capture_path(run_dir, pid)) as f:
        for batch in f.iter_batches(batch_size=rows, use_threads=False):
            t = batch.to_pydict()
            frames = [CsiFrame(
                sensor_id=t["sensor_id"][i], seq=t["seq"][i], host_time=t["host_time"][i],
                timestamp=t["timestamp"][i], rssi=t["rssi"][i], noise_floor=t["noise_floor"][i],
                agc_gain=t["agc_gain"][i], fft_gain=t["fft_gain"][i], channel=t["channel"][i],
                secondary_channel=t["secondary_channel"][i], cwb=t["cwb"][i],
                first_word_invalid=t["first_word_invalid"][i], csi=_NO_CSI, raw=np.frombuffer(t["raw"][i], np.int8),
                fmt=t["fmt"][i], compensated=t["compensated"][i], mac=t["mac"][i], rate=t["rate"][i],
                sig_mode=t["sig_mode"][i], mcs=t["mcs"][i]) for i in range(batch.num_rows)]
            yield frames, np.array([t["pose_x"], t["pose_y"], t["pose_z"]], dtype=np.float64).T.reshape(-1, 3)


def sensor_counts(run_dir: Path, pid: int) -> dict[int, int]:
    """Frames per sensor of one stored capture (one column read)."""
    ids = pq.read_table(capture_path(run_dir, pid), columns=["sensor_id"], use_threads=False)
    values, counts = np.unique(ids.column("sensor_id").to_numpy(), return_counts=True)
    return {int(v): int(c) for v, c in zip(values, counts, strict=True)}


def _staging_root(out: Path) -> Path:
    return out.with_name(out.name + ".rebuild")


def _swap_in(new_dir: Path, out: Path) -> None:
    """Replace folder `out` by the complete folder `new_dir` (same parent). A crash between the two renames
    leaves `out` missing and `<out>.old` beside it; `recover` puts things right on the next import."""
    old = out.with_name(out.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    out.rename(old)
    new_dir.rename(out)
    shutil.rmtree(old, ignore_errors=True)
    shutil.rmtree(new_dir.parent, ignore_errors=True)


def recover(out: Path) -> None:
    staging, old = _staging_root(out), out.with_name(out.name + ".old")
    if not out.exists() and (staging / out.name / META_NAME).exists():
        (staging / out.name).rename(out)  # crashed between the renames: the staged run is complete
    shutil.rmtree(staging, ignore_errors=True)
    if out.exists():
        shutil.rmtree(old, ignore_errors=True)


def rebuild(writer: RunWriter, grid: Grid, out: Path) -> RunWriter:
    """The run under a new grid: every captured point rewritten with its new point id, then swapped in."""
    meta, staging = writer.meta, _staging_root(out)
    shutil.rmtree(staging, ignore_errors=True)
    new = RunWriter.create(staging, grid, session=meta["session"], seed=meta["seed"], drone=meta["drone"],
                           sensors_meta=sensors_meta(grid), name=out.name, notes=meta["notes"])
    new.update(importer=meta.get("importer", {}))
    by_pos = targets_by_position(grid)
    old_targets = {t.point_id: t for t in writer.grid.targets()}
    for pid in sorted(writer.done_points()):
        missing = meta["progress"]["missing_sensors"].get(str(pid), [])
        chunks = ((frames, pose_labels(pose)) for frames, pose in point_chunks(out, pid, CHUNK_ROWS))
        new.write_capture_chunks(by_pos[position_key(old_targets[pid].xyz)], chunks, missing_sensors=missing)
    _swap_in(new.run_dir, out)
    return RunWriter.open(out)
