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
from collector.mission import MissionAborted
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
    p.add_argument("--session", type=int, default=0, help="simulated world session (drift between sessions)")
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


def _sigterm(*_: object) -> None:
    raise KeyboardInterrupt("SIGTERM")


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s")
    logging.getLogger("ciuav.mission").setLevel(logging.WARNING if args.quiet else logging.INFO)
    logging.getLogger("djitellopy").setLevel(logging.WARNING)  # it logs every command and reply
    signal.signal(signal.SIGTERM, _sigterm)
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
        print(f"collect: interrupted: the drone landed and every finished point is saved in {e.run_dir}; "
              f"carry on with `collect --resume {e.run_dir}`", file=sys.stderr)
        return 130
    print(format_summary(result))
    print(result.run_dir)
    return 0 if result.summary["points_left"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
