"""Every flight logged to Rerun (rerun-sdk 0.41): `recordings/<run>/flight.rrd`, replay with `make replay`.

`log.py` is what the mission calls, `writer.py` the thread that talks to the SDK, `scene.py` what the
replay shows (and its blueprint), `replay.py` the segments of a run and the `make replay` command.
"""

from collector.flightlog.log import FlightLog
from collector.flightlog.replay import newest_run, next_rrd_path, replay_command, segments
from collector.flightlog.scene import TIMELINE, blueprint

__all__ = ["TIMELINE", "FlightLog", "blueprint", "newest_run", "next_rrd_path", "replay_command", "segments"]
