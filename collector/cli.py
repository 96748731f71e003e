"""`collect`: fly the grid and record every point (simulated by default).

    collect --grid GRID.yaml [--drone sim|tello] [--tello-host IP] [--session N] [--seed N]
            [--resume RUN_DIR] [--out DIR] [--viewer]
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from collector.collect import CollectInterrupted, CollectOptions, collect, format_summary
from collector.grid import GridError
from collector.hardware import HardwareError
from collector.mission.settings import MissionAborted
from collector.recording import RecordingError


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="collect", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Without --hardware and with --drone sim (the default) everything is simulated: "
                                       "drone, camera, ToF, CSI channel and sensors over UDP on 127.0.0.1.")
    p.add_argument("--grid", type=Path, help="grid file, e.g. grids/5x5.yaml (not needed with --resume)")
    p.add_argument("--drone", choices=("sim", "tello"), default="sim", help="drone adapter (default: sim)")
    p.add_argument("--tello-host", help="Tello IP address (default 192.168.10.1; 127.0.0.1 = the local emulator)")
    p.add_argument("--tello-port", type=int, help="command port of a Tello emulator already running on this host")
    p.add_argument("--emulator-speed", type=float, default=1.0,
                   help="with --tello-host 127.0.0.1: simulated seconds per wall second of the built-in emulator")
    p.add_argument("--hardware", type=Path, help="real sensors (and Tello) file, see docs/hardware.example.yaml")
    p.add_argument("--session", type=_nonnegative, default=0, help="simulated world session (drift between sessions)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated world and drone")
    p.add_argument("--resume", type=Path, metavar="RUN_DIR", help="carry on a stopped run where it stopped")
    p.add_argument("--out", type=Path, default=Path("recordings"), help="where runs are written (./recordings)")
    p.add_argument("--viewer", action="store_true", help="also show the flight live in a Rerun viewer")
    p.add_argument("--no-rerun", action="store_true", help="do not write flight.rrd")
    p.add_argument("--realtime", action="store_true", help="simulator: run in real time, not as fast as possible")
    p.add_argument("--quiet", action="store_true", help="no progress bar, warnings only")
    p.add_argument("--check", action="store_true",
                   help="pre-flight check only (sensors, drone, camera, markers; never takes off): one line per item, "
                        "exit 0 when all pass, 1 otherwise; see docs/hardware.md")
    return p


def _nonnegative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0 (got {text[:40]!r})") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0 (got {value})")
    return value


def _sigterm(*_: object) -> None:
    raise KeyboardInterrupt("SIGTERM")


class _ConsoleFormat(logging.Formatter):
    """A plain line for INFO, the level in front of a warning or an error."""

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        return text if record.levelno < logging.WARNING else f"{record.levelname.lower()}: {text}"


_console: logging.Handler | None = None


class _Stderr(logging.StreamHandler):
    """Writes to whatever `sys.stderr` is when a record comes (a test's captured stream may be closed later)."""

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, _value: object) -> None:
        pass


def _setup_logging(quiet: bool) -> None:
    """Console: INFO (WARNING with --quiet); the run's collect.log (collector.progress): our DEBUG too."""
    global _console
    root = logging.getLogger()
    if _console is not None:  # main() called again in one process (tests)
        root.removeHandler(_console)
    _console = console = _Stderr()
    console.setFormatter(_ConsoleFormat("%(message)s"))
    # The console's threshold is a filter, not a handler level: logging_redirect_tqdm carries a handler's
    # filters over to the handler it puts in its place while the bar is shown, but not its level.
    threshold = logging.WARNING if quiet else logging.INFO
    console.addFilter(lambda record: record.levelno >= threshold)
    root.addHandler(console)
    root.setLevel(logging.INFO)
    for ours in ("ciuav", "collector"):
        logging.getLogger(ours).setLevel(logging.DEBUG)
    logging.getLogger("djitellopy").setLevel(logging.WARNING)  # it logs every command and reply
    logging.captureWarnings(True)  # a library's warnings.warn goes above the bar and into collect.log too


def _interrupted(e: CollectInterrupted) -> str:
    """What really happened to the drone, in one message."""
    where = f"every finished point is saved in {e.run_dir}; carry on with `collect --resume {e.run_dir}`" \
        if e.run_dir else "no run folder was started"
    if e.landing == "not flown":
        return f"collect: interrupted ({e.signal}) before take-off: nothing flew; {where}"
    if e.emergency:
        return f"collect: EMERGENCY STOP: the motors were cut ({e.landing.split(': ', 1)[-1]}); {where}"
    if e.landing == "landed":
        return f"collect: interrupted ({e.signal}): the drone landed; {where}"
    return f"collect: interrupted ({e.signal}): drone {e.landing}; {where}"


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt as e:  # before collect() took over the signals (start-up): nothing flies yet
        if isinstance(e, CollectInterrupted):
            print(_interrupted(e), file=sys.stderr)
        else:
            print("collect: interrupted before take-off: nothing flew", file=sys.stderr)
        return 130


def _main(argv: list[str] | None) -> int:
    args = parser().parse_args(argv)
    _setup_logging(args.quiet)
    signal.signal(signal.SIGTERM, _sigterm)  # until collect() installs its own (collector.interrupts)
    opts = CollectOptions(grid=args.grid, drone=args.drone, tello_host=args.tello_host, tello_port=args.tello_port,
                          session=args.session, seed=args.seed, resume=args.resume, out=args.out,
                          viewer=args.viewer, rerun=not args.no_rerun, hardware=args.hardware,
                          realtime=args.realtime, emulator_speed=args.emulator_speed, progress=not args.quiet)
    try:
        if args.check:
            from collector.preflight import run_check

            return run_check(opts)
        result = collect(opts)
    except (GridError, HardwareError, RecordingError, MissionAborted, ValueError, NotImplementedError) as e:
        print(f"collect: error: {e}", file=sys.stderr)
        return 2
    except CollectInterrupted as e:
        print(_interrupted(e), file=sys.stderr)
        return 130
    if result.summary.get("already_complete"):
        print(f"collect: {result.run_dir} is already complete (every point captured and verified): nothing to fly")
        return 0
    print(format_summary(result, rerun=not args.no_rerun))
    return 0 if result.summary["points_left"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
