"""`localize import esp-csi` cannot exhaust the machine (issue 14, item 9): a log is streamed, so the peak memory
does not grow with the file; the import commands never load torch; a refused argument exits cleanly, every time.
Each check runs in a fresh interpreter (peak RSS and loaded modules are per process)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from _esp_logs import desktop_lines, write_desktop_file

from collector.csi.columns import HEADERS
from collector.csi.frame import ESP_RADAR

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))

# `localize import esp-csi LOG` with small blocks and chunks, then the process's peak RSS (kB) and frames stored.
_IMPORT = """
import resource, sys
from pathlib import Path
import pyarrow.parquet as pq
import localization.import_esp as ie
from localization.cli import main
ie.BLOCK_BYTES, ie.CHUNK_ROWS = 256 << 10, 1024
assert main(["import", "esp-csi", sys.argv[1], "--position", "1,1,1", "--out", sys.argv[2]]) == 0
rows = sum(pq.read_metadata(p).num_rows for p in (Path(sys.argv[2]) / "captures").glob("*.parquet"))
print("PEAK", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, rows)
"""


def _log(path: Path, frames: int) -> Path:
    with open(path, "w") as f:
        f.write(HEADERS[ESP_RADAR] + "\n")
        for start in range(0, frames, 5000):
            f.write("\n".join(desktop_lines(min(5000, frames - start), start_s=start * 0.02)) + "\n")
    return path


def _peak_kb(log: Path, out: Path) -> tuple[int, int]:
    p = subprocess.run([sys.executable, "-c", _IMPORT, str(log), str(out)], env=ENV, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    peak, rows = map(int, p.stdout.split("PEAK")[1].split())
    return peak, rows


def test_peak_memory_does_not_grow_with_the_log(tmp_path: Path) -> None:
    """3,500 frames (2 MB) and 14,000 (9 MB) at one position: before streaming, the 4x file held 10,500 more
    frames in memory at once (~20 MB more); streamed, both peak at the same block and chunk."""
    small, large = _log(tmp_path / "small.csv", 3500), _log(tmp_path / "large.csv", 14000)
    peak_small, rows_small = _peak_kb(small, tmp_path / "r1")
    peak_large, rows_large = _peak_kb(large, tmp_path / "r2")
    assert (rows_small, rows_large) == (3500, 14000)
    assert peak_large - peak_small < 8 * 1024, (peak_small, peak_large)  # kB


def test_import_commands_never_load_torch(tmp_path: Path) -> None:
    log = write_desktop_file(tmp_path / "one.csv", 40)
    code = ("import sys\nfrom localization.cli import main\n"
            "rc = main(sys.argv[1:])\n"
            "print('LOADED', *sorted(m for m in ('torch', 'sklearn', 'localization.zoo') if m in sys.modules))\n"
            "sys.exit(rc)\n")
    p = subprocess.run([sys.executable, "-c", code, "import", "esp-csi", str(log), "--position", "1,1,1",
                        "--out", str(tmp_path / "run")], env=ENV, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "imported 40 samples at 1 points" in p.stdout
    assert p.stdout.split("LOADED")[1].split() == []


def test_refused_arguments_exit_cleanly_every_time(tmp_path: Path) -> None:
    """Each refusal, 8 times in a fresh process: exit 2 (never SIGABRT from a native thread left running at
    exit) and one line on stderr that names the option."""
    log = write_desktop_file(tmp_path / "one.csv", 3)
    cases = ((["--sensor", "-1", "--position", "1,1,1"], "--sensor: sensor id must be an integer 1..255 (got -1)"),
             (["--position", "1e9,1,1"], "--position: position [1000000000.0, 1.0, 1.0] outside the room frame"))
    for args, needle in cases:
        for _ in range(8):
            p = subprocess.run([sys.executable, "-m", "localization.cli", "import", "esp-csi", str(log), *args,
                                "--out", str(tmp_path / "r")], env=ENV, capture_output=True, text=True, timeout=60)
            assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
            lines = p.stderr.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("localize: error: ") and needle in lines[0], p.stderr
    assert not (tmp_path / "r").exists()
