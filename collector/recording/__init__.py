"""Recorded runs on disk: one folder per run, `meta.json` plus one parquet file per captured point-height.

`meta` (meta.json schema, validation, paths, errors), `capture` (one capture file's columns), `writer`
(`RunWriter`), `reader` (`read_run`, `read_runs`, `Frames`). The format is documented in
docs/recording-format.md.
"""

from collector.recording.meta import (
    META_NAME,
    ORDER_NEG_FIRST,
    ORDER_POS_FIRST,
    RecordingError,
    RecordingWriteError,
    capture_path,
    safe_run_dir,
)
from collector.recording.reader import Frames, Run, read_run, read_runs
from collector.recording.writer import RunWriter

__all__ = [
    "META_NAME", "ORDER_NEG_FIRST", "ORDER_POS_FIRST", "Frames", "RecordingError", "RecordingWriteError", "Run",
    "RunWriter", "capture_path", "read_run", "read_runs", "safe_run_dir",
]
