"""Lab-scale import: a whole session from a manifest, the desktop tool's files, bad header values, the CLI."""

from __future__ import annotations

import os
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from _esp_logs import desktop_lines, write_desktop_file, write_session

from collector.csi.columns import HEADERS
from collector.csi.frame import ESP_RADAR
from collector.recording import read_run
from localization.cli import main
from localization.import_esp import import_esp_csi, import_session, read_manifest
from localization.import_grid import ImporterError

ROOT = Path(__file__).resolve().parents[1]


def test_desktop_tool_file_of_2000_rows_imports_every_row_on_its_wall_clock(tmp_path: Path) -> None:
    path = write_desktop_file(tmp_path / "csi_data.csv", 2000)
    out = import_esp_csi([path], (1.0, 1.0, 1.0), tmp_path / "run", sensor=2)
    run = read_run(out)
    f = run.frames
    assert len(f) == 2000 and set(f.sensor_id) == {2}
    t0 = datetime(2025, 8, 26, 9, 30, 16, 322000, tzinfo=UTC).timestamp()
    np.testing.assert_allclose(f.host_time, t0 + np.arange(2000) * 0.02, atol=1e-6)  # the tool's own clock
    report = run.meta["importer"]["imports"][0]
    assert report["frames"] == 2000 and report["clock"] == "wall clock" and report["stats"]["headers"] == 1


def test_out_of_range_header_values_drop_their_lines_only(tmp_path: Path) -> None:
    lines = desktop_lines(50)
    cols = HEADERS[ESP_RADAR].split(",")
    bad = {3: ("rssi", "40000"), 7: ("channel", "70000"), 11: ("cwb", "300"), 20: ("agc_gain", "70000"),
           30: ("rssi", "9" * 30)}  # the last beyond int64
    for row, (name, value) in bad.items():
        parts = lines[row].split(",")
        parts[cols.index({"channel": "channel_primary", "cwb": "cwb"}.get(name, name))] = value
        lines[row] = ",".join(parts)
    path = tmp_path / "log.csv"
    path.write_text("\n".join(lines) + "\n")
    run = read_run(import_esp_csi([path], (1.0, 1.0, 1.0), tmp_path / "run", sensor=1))
    assert len(run.frames) == 45
    np.testing.assert_array_equal(np.unique(run.frames.seq), [k for k in range(50) if k not in bad])
    stats = run.meta["importer"]["imports"][0]["stats"]
    assert stats["out_of_range"] == 5
    assert stats["out_of_range_fields"] == {"rssi": 2, "channel": 1, "cwb": 1, "agc_gain": 1}
    # nothing usable: the error names the input file, the line, the field and the value
    only_bad = tmp_path / "bad.csv"
    only_bad.write_text(HEADERS[ESP_RADAR] + "\n" + "\n".join(lines[row] for row in bad) + "\n")
    with pytest.raises(ImporterError, match=r"bad.csv: no usable CSI lines .*line 2: rssi = 40000 "
                                            r"\(the chip prints -128\.\.127\)"):
        import_esp_csi([only_bad], (1.0, 1.0, 1.0), tmp_path / "run2")
    assert not (tmp_path / "run2").exists()


@pytest.mark.parametrize("order", ["ascending", "descending"])
def test_positions_imported_in_any_height_order(tmp_path: Path, order: str) -> None:
    heights = [0.75, 1.05, 1.35, 1.65]
    path = write_desktop_file(tmp_path / "log.csv", 5)
    for z in heights if order == "ascending" else heights[::-1]:
        import_esp_csi([path], (0.6, 0.6, z), tmp_path / "run", sensor=1)
    run = read_run(tmp_path / "run")
    assert sorted(np.unique(run.frames.pose[:, 2]).tolist()) == heights


def test_manifest_imports_a_session_in_one_pass(tmp_path: Path) -> None:
    manifest = write_session(tmp_path / "logs", [0.6, 0.9], [0.6, 1.2], [0.75, 1.05, 1.35, 1.65], frames=6)
    entries = read_manifest(manifest)
    assert len(entries) == 2 * 2 * 4 * 3 and entries[0].file.parent == tmp_path / "logs"
    out = import_session(entries, tmp_path / "run")
    run = read_run(out)
    f = run.frames
    assert len(run.meta["progress"]["done"]) == 16 and len(f) == 16 * 3 * 6
    assert run.meta["progress"]["resumes"] == []  # written once: no reopen, no rebuild
    for pid in np.unique(f.point_id):
        at = f.point_id == pid
        assert len(np.unique(f.pose[at], axis=0)) == 1 and sorted(np.unique(f.sensor_id[at])) == [1, 2, 3]
    np.testing.assert_allclose(f.target, f.pose, atol=1e-6)
    # a second manifest with a new position adds to the run (grid grown, rebuilt once)
    more = write_session(tmp_path / "more", [1.2], [0.6], [0.75], frames=4)
    import_session(read_manifest(more), out)
    assert len(read_run(out).frames) == len(f) + 3 * 4


def test_manifest_errors_name_the_file_line_and_column(tmp_path: Path) -> None:
    m = tmp_path / "m.csv"
    m.write_text("file,sensor,x,y,z\na.csv,1,1,1,1\n")
    with pytest.raises(ImporterError, match="missing session"):
        read_manifest(m)
    m.write_text("file,sensor,x,y,z,session\na.csv,1,1,1,1,0\nb.csv,1,1,one,1,0\n")
    with pytest.raises(ImporterError, match=r"m.csv line 3: y must be a number \(got 'one'\)"):
        read_manifest(m)
    m.write_text("file,sensor,x,y,z,session\na.csv,-1,1,1,1,0\n")
    with pytest.raises(ImporterError, match=r"m.csv line 2: sensor id must be an integer 1..255 \(got -1\)"):
        read_manifest(m)
    m.write_text("file,sensor,x,y,z,session\na.csv,1,1,1,1,0\nb.csv,2,1,1,1,1\n")
    with pytest.raises(ImporterError, match="one run holds one session"):
        import_session(read_manifest(m), tmp_path / "run")


def test_cli_manifest_and_clean_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    manifest = write_session(tmp_path / "logs", [0.6], [0.6, 0.9], [1.0], frames=3)
    assert main(["import", "esp-csi", "--manifest", str(manifest), "--out", str(tmp_path / "run")]) == 0
    assert "2 positions, 18 frames imported" in capsys.readouterr().out
    log = write_desktop_file(tmp_path / "one.csv", 3)
    for args, needle in ((["--sensor", "-1", "--position", "1,1,1"], "--sensor: sensor id must be an integer 1..255"),
                         (["--position", "1e9,1,1"], "--position: position [1000000000.0, 1.0, 1.0] outside")):
        assert main(["import", "esp-csi", str(log), *args, "--out", str(tmp_path / "r2")]) == 2
        assert needle in capsys.readouterr().err
    assert not (tmp_path / "r2").exists()


def test_import_error_exit_leaves_no_native_thread_behind(tmp_path: Path) -> None:
    """The SIGABRT at exit ("terminate called without an active exception") came from Arrow's CPU thread pool,
    started by the parse, being torn down at exit; an import must not start it. Threads counted from /proc at
    exit in a fresh interpreter, after a log of 3,000 lines was parsed and refused (every rssi out of range)."""
    log = tmp_path / "one.csv"
    bad = [",".join(p[:6] + ["40000"] + p[7:]) for p in (line.split(",") for line in desktop_lines(3000))]
    log.write_text("\n".join(bad) + "\n")
    code = ("import atexit, os, sys\n"
            "import pyarrow, numpy\n"
            "from localization.import_esp import import_esp_csi\n"
            "from localization.import_grid import ImporterError\n"
            "base = len(os.listdir('/proc/self/task'))\n"
            "atexit.register(lambda: print('THREADS', base, len(os.listdir('/proc/self/task')), file=sys.stderr))\n"
            "try:\n"
            f"    import_esp_csi([{str(log)!r}], (1.0, 1.0, 1.0), {str(tmp_path / 'r')!r})\n"
            "except ImporterError as e:\n"
            "    print(e, file=sys.stderr)\n"
            "    sys.exit(2)\n")
    p = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, PYTHONPATH=str(ROOT)),
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "one.csv: no usable CSI lines" in p.stderr, p.stderr[-2000:]
    base, at_exit = map(int, p.stderr.rsplit("THREADS", 1)[1].split())
    assert at_exit <= base + 1, p.stderr[-500:]  # at most jemalloc's background thread is new
