"""Every flight logged to Rerun (rerun-sdk 0.41): `recordings/<run>/flight.rrd`, replay with `rerun FILE`.

One `FlightLog` per flight segment. A resumed run writes `flight.2.rrd`, `flight.3.rrd`... with the same
recording id, so `rerun recordings/<run>/*.rrd` shows the whole run as one recording. Hot-path calls are
throttled in simulated time so logging never dominates a fast simulated mission.
"""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from collector.grid import Box, Grid, Target

TIMELINE = "flight_time"
DONE_COLOR, TODO_COLOR, CURRENT_COLOR = (40, 200, 90), (150, 150, 150), (255, 190, 0)


def _box_strips(b: Box) -> list[np.ndarray]:
    (x0, y0, z0), (x1, y1, z1) = b.min, b.max
    bottom = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0], [x0, y0, z0]])
    top = bottom.copy()
    top[:, 2] = z1
    posts = [np.array([bottom[i], top[i]]) for i in range(4)]
    return [bottom, top, *posts]


def blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/room", name="Room"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="/camera", name="Downward camera"),
                rrb.TimeSeriesView(origin="/plots", name="ToF, height, PID, rc, battery"),
                rrb.BarChartView(origin="/csi", name="CSI amplitude (last capture)"),
                rrb.TextLogView(origin="/log", name="State machine"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def next_rrd_path(run_dir: Path) -> Path:
    path = run_dir / "flight.rrd"
    n = 2
    while path.exists():
        path = run_dir / f"flight.{n}.rrd"
        n += 1
    return path


class FlightLog:
    """Writes one flight segment; `viewer=True` also streams it to a spawned viewer."""

    CAMERA_PERIOD_S = 2.0
    POSE_PERIOD_S = 1.0
    SERIES_PERIOD_S = 1.0
    TRAIL_LEN = 300
    TRAIL_PERIOD_S = 5.0

    def __init__(self, run_dir: Path, recording_id: str | None = None, viewer: bool = False, enabled: bool = True):
        self.path = next_rrd_path(run_dir)
        self.recording_id = recording_id or str(uuid.uuid4())
        self.enabled = enabled
        self.rec = rr.RecordingStream("ciuav_flight", recording_id=self.recording_id)
        if enabled:
            sinks = [rr.FileSink(str(self.path))]
            if viewer:
                rr.spawn(connect=False)
                sinks.append(rr.GrpcSink())
            self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        self._last: dict[str, float] = {}
        self._named: set[str] = set()
        self._trail: dict[str, list] = {"true": [], "estimate": []}

    # -- helpers -------------------------------------------------------------------------------

    def _due(self, key: str, t: float, period: float) -> bool:
        if t - self._last.get(key, -1e9) < period:
            return False
        self._last[key] = t
        return True

    def _time(self, t: float) -> None:
        self.rec.set_time(TIMELINE, duration=t)

    # -- static scene --------------------------------------------------------------------------

    def log_setup(self, grid: Grid, targets: list[Target], done: set[int]) -> None:
        if not self.enabled:
            return
        room = Box((0.0, 0.0, 0.0), (grid.room.size[0], grid.room.size[1], grid.room.ceiling))
        self.rec.log("room/walls", rr.LineStrips3D(_box_strips(room), colors=(90, 90, 110)), static=True)
        self.rec.log("room/geofence", rr.LineStrips3D(_box_strips(grid.geofence), colors=(220, 60, 60)), static=True)
        if grid.keep_out:
            strips = [s for b in grid.keep_out for s in _box_strips(b)]
            self.rec.log("room/keep_out", rr.LineStrips3D(strips, colors=(255, 120, 0)), static=True)
        self.rec.log("room/sensors", rr.Points3D(grid.sensor_positions(), radii=0.08, colors=(60, 140, 255),
                                                 labels=[f"sensor {s.id}" for s in grid.room.sensors]), static=True)
        markers = np.array([[m.x, m.y, 0.0] for m in grid.aruco.markers])
        self.rec.log("room/markers", rr.Points3D(markers, radii=grid.aruco.marker_size / 2, colors=(30, 30, 30)),
                     static=True)
        self.log_targets(0.0, targets, done)

    def log_targets(self, t: float, targets: list[Target], done: set[int], current: int | None = None) -> None:
        if not self.enabled:
            return
        self._time(t)
        colors = [CURRENT_COLOR if p.point_id == current else DONE_COLOR if p.point_id in done else TODO_COLOR
                  for p in targets]
        self.rec.log("room/targets", rr.Points3D([p.xyz for p in targets], radii=0.03, colors=colors))

    # -- flight --------------------------------------------------------------------------------

    def log_pose(self, t: float, name: str, xyz, yaw_deg: float) -> None:
        """name: "true" (simulator) or "estimate" (vision + ToF)."""
        if not self.enabled or not self._due(f"pose/{name}", t, self.POSE_PERIOD_S):
            return
        self._time(t)
        p = np.asarray(xyz, dtype=float)
        color = (0, 200, 255) if name == "true" else (255, 60, 200)
        yaw = np.radians(yaw_deg)  # Tello yaw: clockwise from room +x seen from above
        self.rec.log(f"room/drone/{name}", rr.Points3D([p], radii=0.06, colors=color),
                     rr.Arrows3D(origins=[p], vectors=[[0.3 * np.cos(yaw), -0.3 * np.sin(yaw), 0.0]], colors=color))
        trail = self._trail[name]
        trail.append(p)
        del trail[: -self.TRAIL_LEN]
        if len(trail) > 1 and self._due(f"trail/{name}", t, self.TRAIL_PERIOD_S):
            self.rec.log(f"room/trail/{name}", rr.LineStrips3D([np.array(trail)], colors=color, radii=0.01))

    def log_camera(self, t: float, image: np.ndarray, corners: list[np.ndarray] | None = None,
                   ids: list[int] | None = None) -> None:
        if not self.enabled or not self._due("camera", t, self.CAMERA_PERIOD_S):
            return
        self._time(t)
        self.rec.log("camera/image", rr.Image(image).compress(jpeg_quality=70))
        if corners:
            strips = [np.vstack([c.reshape(4, 2), c.reshape(4, 2)[:1]]) for c in corners]
            self.rec.log("camera/markers", rr.LineStrips2D(strips, colors=(0, 255, 0),
                                                           labels=[str(i) for i in (ids or [])] or None))
        else:
            self.rec.log("camera/markers", rr.Clear(recursive=False))

    def log_series(self, t: float, groups: dict[str, dict[str, float]]) -> None:
        """One plot per group, one line per key: {"rc": {"lr": .., "fb": ..}, "battery_pct": {...}}."""
        if not self.enabled or not self._due("series", t, self.SERIES_PERIOD_S):
            return
        self._time(t)
        for group, values in groups.items():
            if group not in self._named:
                self.rec.log(f"plots/{group}", rr.SeriesLines(names=list(values)), static=True)
                self._named.add(group)
            self.rec.log(f"plots/{group}", rr.Scalars([float(v) for v in values.values()]))

    def log_event(self, t: float, text: str, level: str = "INFO") -> None:
        if not self.enabled:
            return
        self._time(t)
        self.rec.log("log/transitions", rr.TextLog(text, level=level))

    def log_capture(self, t: float, point_id: int, amplitudes: dict[int, np.ndarray]) -> None:
        """Mean CSI amplitude per subcarrier of each sensor for one captured point."""
        if not self.enabled:
            return
        self._time(t)
        for sid, amp in amplitudes.items():
            if amp.size:
                self.rec.log(f"csi/sensor_{sid}", rr.BarChart(np.nanmean(amp, axis=0).astype(np.float32)))
        self.log_event(t, f"captured point {point_id}: " + ", ".join(
            f"sensor {s}: {len(a)} frames" for s, a in sorted(amplitudes.items())))

    def close(self) -> None:
        if self.enabled:
            self.rec.flush()
            self.rec.disconnect()
