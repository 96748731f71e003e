"""`collect` as a person sees it on a terminal: run under a pseudo-terminal, the output rendered by a terminal
emulator (pyte), then read line by line: one live progress bar, log lines above it, none glued to a bar."""

import fcntl
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pyte
from _paths import ROOT

QUICK = ROOT / "grids" / "quick.yaml"
COLS, ROWS = 120, 40
BAR = re.compile(r"^points: +\d+%\|[^|]*\| \d+/\d+ \[[^\]]*\]$")  # a whole line that is a tqdm bar, and only that


def run_in_terminal(argv: list[str], timeout_s: float = 180.0) -> tuple[int, bytes]:
    """Run `argv` with stdin, stdout and stderr on a COLS x ROWS pseudo-terminal; its exit code and raw output."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", ROWS, COLS, 0, 0))
    env = dict(os.environ, PYTHONPATH=str(ROOT), COLUMNS=str(COLS), LINES=str(ROWS), TERM="xterm")
    proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, cwd=ROOT, env=env, start_new_session=True)
    os.close(slave)
    out, deadline = bytearray(), time.monotonic() + timeout_s
    try:
        while True:
            ready, _, _ = select.select([master], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                proc.kill()
                raise AssertionError(f"{argv} did not finish in {timeout_s} s; output so far:\n{out.decode()[-3000:]}")
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: every process holding the terminal has closed it
                break
            if not chunk:
                break
            out += chunk
        return proc.wait(timeout=30), bytes(out)
    finally:
        os.close(master)


def render(raw: bytes, rows: int = 2000) -> list[str]:
    """The lines a terminal COLS wide shows for `raw`: carriage returns, erases and cursor moves applied.
    A screen taller than the pty keeps what a real one would have scrolled off (tqdm draws relative to the
    cursor, never at absolute rows, so the height changes nothing else)."""
    screen = pyte.Screen(COLS, rows)
    stream = pyte.ByteStream(screen)
    stream.feed(raw)  # as read from the pty: its line discipline has already turned each \n into \r\n
    lines = [line.rstrip() for line in screen.display]
    while lines and not lines[-1]:
        lines.pop()
    return lines


def test_collect_on_a_terminal_keeps_one_live_bar(tmp_path):
    out = tmp_path / "runs"
    code, raw = run_in_terminal([sys.executable, "-m", "collector.cli", "--grid", str(QUICK), "--out", str(out),
                                 "--no-rerun"])
    lines = render(raw)
    screen = "\n".join(lines)
    assert code == 0, screen
    assert b"\r" in raw and b"%|" in raw, "no progress bar drawn: stderr was not taken for a terminal"

    bars = [i for i, line in enumerate(lines) if "%|" in line or "pt/s" in line]
    assert len(bars) == 1, f"{len(bars)} lines hold a progress bar:\n{screen}"
    bar = lines[bars[0]]
    assert BAR.match(bar), f"something is glued to the bar: {bar!r}"
    assert "8/8" in bar and "100%" in bar

    # Every log line starts a line of its own, above the bar; the summary comes after it.
    log_lines = [i for i, line in enumerate(lines) if " -> " in line]
    assert len(log_lines) >= 8 * 4, screen  # goto, settle, capture and saved for each of the 8 points
    assert all(lines[i].startswith("t=") for i in log_lines), screen
    assert max(log_lines) < bars[0] < lines.index(next(x for x in lines if x.startswith("run: "))), screen

    # What is printed is rounded, per sensor where the grid's `frames` is, and the run path is printed once.
    run_dir = next(out.iterdir())
    assert screen.count(str(run_dir)) == 1, screen
    assert "replay:" not in screen  # --no-rerun: there is no flight.rrd to replay
    assert not re.search(r"\d\.\d{4,}", screen), screen  # no unrounded floats
    saved = [line for line in lines if " saved (" in line]
    assert len(saved) == 8 and all(re.search(r"frames per sensor, of 100: 1: \d+, 2: \d+, 3: \d+[;)]", s)
                                   for s in saved), "\n".join(saved)
    assert "seed " not in screen  # the planner's per-seed lines are for the log file

    # The log file holds everything, DEBUG included, with timestamps.
    log = (run_dir / "collect.log").read_text()
    assert re.search(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{3} DEBUG +ciuav\.mission: +seed ", log, re.M), log
    assert re.search(r"^\S+ \S+ INFO +ciuav\.mission: t=\S+ capture -> next: point \d+ saved", log, re.M), log
    assert log.count(" saved (") == 8


def test_quiet_on_a_terminal_prints_no_bar_and_no_info(tmp_path):
    code, raw = run_in_terminal([sys.executable, "-m", "collector.cli", "--grid", str(QUICK),
                                 "--out", str(tmp_path), "--no-rerun", "--quiet"])
    lines = render(raw)
    assert code == 0, "\n".join(lines)
    assert not any("%|" in line or " -> " in line for line in lines), "\n".join(lines)
    assert lines[0].startswith("run: ") and Path(lines[0].split()[1]).is_dir()
    assert "DEBUG" in (Path(lines[0].split()[1]) / "collect.log").read_text()


def test_warnings_and_state_changes_go_above_the_bar(tmp_path):
    # The CLI's logging, a flight with markers hidden and a sensor silent: warnings show, each on a line of its own.
    script = ("import sys; from collector import cli; from collector.collect import CollectOptions, collect; "
              "from collector.sim.faults import FaultPlan; cli._setup_logging(quiet=False); "
              "plan = FaultPlan(hide_markers=[(11.8, 13.5)], silent_sensors={1: [(11.0, 22.0)]}); "
              "collect(CollectOptions(grid=sys.argv[1], out=sys.argv[2], rerun=False, faults=plan))")
    code, raw = run_in_terminal([sys.executable, "-c", script, str(QUICK), str(tmp_path)])
    lines = render(raw)
    screen = "\n".join(lines)
    assert code == 0, screen
    warnings = [line for line in lines if "warning: " in line]
    assert len(warnings) >= 2 and any("too few frames" in w for w in warnings), screen
    assert all(re.match(r"warning: t=\d+\.\ds point \d+: ", w) for w in warnings), screen
    bars = [line for line in lines if "%|" in line]
    assert len(bars) == 1 and BAR.match(bars[0]) and lines[-1] == bars[0], screen
    log = next(tmp_path.iterdir()).joinpath("collect.log").read_text()
    assert log.count(" WARNING ciuav.mission: ") == len(warnings), log
