"""A seed fixes the whole simulated run: every capture column (CSI, host times, labels, true pose) and the
meta stats repeat bit for bit, whatever the process layout (the simulated sensors in their own process, or
in the mission's) and also when CPU hogs compete with the run for the processor."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
from _missions import fly

from collector.recording.meta import CAPTURES

HOG = "import time\nt = time.monotonic() + 120\nwhile time.monotonic() < t: pass\n"  # ends by itself, whatever


def _captures(run_dir: Path) -> dict[str, object]:
    return {p.name: pq.read_table(p) for p in sorted((run_dir / CAPTURES).glob("*.parquet"))}


def _stats(run_dir: Path) -> dict:
    meta = json.loads((run_dir / "meta.json").read_text())
    return meta["status_info"]["stats"]


def test_seeded_quick_run_repeats_bit_for_bit_under_load(tmp_path, monkeypatch):
    quiet = fly(tmp_path / "quiet", seed=3).run_dir  # sensors in their own process
    monkeypatch.setenv("CIUAV_SIM_SENSORS", "thread")
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(2)]
    try:
        loaded = fly(tmp_path / "loaded", seed=3).run_dir
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
    a, b = _captures(quiet), _captures(loaded)
    assert a.keys() == b.keys() and len(a) == 8
    for name, table in a.items():
        other = b[name]
        assert table.column_names == other.column_names
        for col in table.column_names:
            assert table[col].equals(other[col]), f"{name}: column {col} differs between the two runs"
        assert "host_time" in table.column_names and "true_x" in table.column_names
    assert _stats(quiet) == _stats(loaded)
