"""The flight log can never hang or end a flight (issue 14, item 10): a full disk, a sink that raises or
blocks, a bug in the logging code: logging stops with its reason and a count of what was dropped, and
the drone flies, captures and lands as if nothing happened."""

import errno
import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from _missions import check_run, fly

import collector.flightlog.log as fl_log
from collector.flightlog import FlightLog
from collector.flightlog.writer import LogWriter


def _steps(fl: FlightLog, n: int, image: np.ndarray | None = None) -> None:
    for i in range(n):
        t = 0.1 * i
        fl.log_step(t, estimate=(1.0, 2.0, 1.0, 0.0), truth=(1.0, 2.0, 1.0, 0.0), setpoint=None,
                    image=image, attitude=(0.0, 0.0), series={"battery": [90.0]})


def test_writer_stops_on_the_first_error_and_counts_what_it_drops():
    calls = []

    def boom(i):
        calls.append(i)
        raise OSError(errno.ENOSPC, "No space left on device")

    w = LogWriter(maxsize=8)
    assert w.submit(boom, 0)
    deadline = time.monotonic() + 10
    while w.error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert "ENOSPC" in w.error
    assert not any(w.submit(boom, i) for i in range(1, 20))  # refused at once, counted
    assert w.dropped == 19 and calls == [0]
    assert w.close(5.0) is False


def test_a_blocked_sink_never_blocks_the_caller_and_the_watchdog_gives_up():
    release = threading.Event()
    w = LogWriter(maxsize=4, watchdog_s=0.3)
    w.submit(release.wait)  # the writer is now stuck "in the SDK"
    time.sleep(0.05)
    accepted = sum(w.submit(lambda: None) for _ in range(100))  # would hang here if submit waited
    assert accepted == 4 and w.dropped == 96 and w.error is None
    time.sleep(0.4)
    assert not w.submit(lambda: None)
    assert "stuck" in w.error and w.dropped == 97
    t0 = time.monotonic()
    assert w.close(0.5) is False  # abandons the stuck thread instead of waiting on it
    assert time.monotonic() - t0 < 5
    release.set()


def test_an_unwritable_file_stops_the_log_with_enospc_and_nothing_raises(tmp_path, monkeypatch):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    monkeypatch.setattr(fl_log, "next_rrd_path", lambda run_dir: Path("/dev/full"))
    fl = FlightLog(tmp_path)
    _steps(fl, 2000)
    fl.close(5.0)
    assert fl.error is not None and "No space left on device" in fl.error
    assert fl.report()["1"]["stopped"] == fl.error


def _tiny_disk(tmp_path: Path, size: str) -> Path:
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if shutil.which("mount") is None or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    return mnt


def test_a_disk_that_fills_mid_flight_stops_the_log_and_says_disk_full(tmp_path):
    mnt = _tiny_disk(tmp_path, "256k")
    try:
        fl = FlightLog(mnt)
        rng = np.random.default_rng(0)
        for _ in range(40):  # noisy images do not compress: the 256 KB fill within a few of them
            _steps(fl, 25, image=rng.integers(0, 255, (240, 320), dtype=np.uint8))
            fl._last.pop("camera", None)
            time.sleep(0.02)
        fl.close(10.0)
        assert fl.error is not None and "disk full" in fl.error and "ENOSPC" in fl.error, fl.error
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _flaky_batches(monkeypatch, after: int, failure):
    real = FlightLog._write_batch
    n = {"calls": 0}

    def write_batch(self, cols):
        n["calls"] += 1
        if n["calls"] > after:
            failure()
        return real(self, cols)

    monkeypatch.setattr(FlightLog, "_write_batch", write_batch)
    return n


def _enospc():
    raise OSError(errno.ENOSPC, "No space left on device")


def test_mission_flies_on_when_the_flight_log_disk_fills(tmp_path, monkeypatch, caplog):
    # A quick-grid flight makes only a few batches (one per 60 s of flight or 2 s of wall time): fail the first,
    # so the later ones are dropped.
    n = _flaky_batches(monkeypatch, after=0, failure=_enospc)
    with caplog.at_level(logging.WARNING, logger="ciuav.flightlog"):
        result = fly(tmp_path, rerun=True)
    check_run(result.run_dir)  # every point captured and saved, the run complete
    meta = json.loads((result.run_dir / "meta.json").read_text())
    assert meta["status"] == "complete"
    stopped = meta["flight_log"]["1"]
    assert "ENOSPC" in stopped["stopped"] and stopped["dropped_batches"] >= 1
    assert n["calls"] == 1  # nothing written after the first failure
    assert any("flight log stopped" in r.getMessage() for r in caplog.records)


def test_mission_flies_on_and_ends_when_the_flight_log_sink_hangs(tmp_path, monkeypatch):
    release = threading.Event()
    monkeypatch.setattr(FlightLog, "WATCHDOG_S", 0.5)
    monkeypatch.setattr(FlightLog, "CLOSE_TIMEOUT_S", 1.0)
    _flaky_batches(monkeypatch, after=0, failure=release.wait)  # the sink blocks forever, like a lost disk
    try:
        t0 = time.monotonic()
        result = fly(tmp_path, rerun=True)
        wall = time.monotonic() - t0
    finally:
        release.set()
    check_run(result.run_dir)
    meta = json.loads((result.run_dir / "meta.json").read_text())
    assert "stuck" in meta["flight_log"]["1"]["stopped"] and meta["flight_log"]["1"]["dropped_batches"] > 0
    assert wall < 120  # it ended: a hang here is the failure


def test_a_mission_with_a_hanging_sink_exits(tmp_path):
    """The whole CLI process ends (Rerun's exit hook must not wait on the stuck sink either)."""
    code = f"""
import sys, threading
sys.path.insert(0, {str(Path(__file__).parent)!r})
from collector.flightlog import FlightLog
FlightLog.WATCHDOG_S, FlightLog.CLOSE_TIMEOUT_S = 0.5, 1.0
real = FlightLog._write_batch
calls = [0]
def write_batch(self, cols):
    calls[0] += 1
    if calls[0] > 2:
        threading.Event().wait()
    return real(self, cols)
FlightLog._write_batch = write_batch
from _missions import fly
r = fly(__import__("pathlib").Path({str(tmp_path)!r}), rerun=True)
print("points", r.summary["points_done"])
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180,
                       env=dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1])))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "points 8" in r.stdout


def test_a_bug_in_the_logging_code_does_not_end_the_flight(tmp_path, monkeypatch):
    def broken(self, *a, **k):
        raise TypeError("float() argument must be a string or a real number, not 'NoneType'")

    monkeypatch.setattr(FlightLog, "_add", broken)  # the control-thread side of log_step
    result = fly(tmp_path, rerun=True)
    check_run(result.run_dir)
    meta = json.loads((result.run_dir / "meta.json").read_text())
    assert "TypeError" in meta["flight_log"]["1"]["stopped"]
