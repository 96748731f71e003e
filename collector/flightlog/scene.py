"""What the replay looks like: entity paths, colours, the static room, geometry, and the blueprint.

Every plot has its own view (one unit per axis, distinct colours, names that say what and in which unit),
so battery percentages never flatten metres. The blueprint opens on the flight timeline, playing at
`PLAYBACK_SPEED`; the state timeline and the event log are one click from any transition.
"""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from collector.frames import CAMERA_TO_BODY, body_to_room_rotation, camera_position
from collector.grid import Box, Grid
from collector.vision import marker_corners

TIMELINE = "flight_time"
PLAYBACK_SPEED = 10.0  # a 5x5 mission is ~2 simulated hours: ~13 minutes at 10x
DONE_COLOR, TODO_COLOR, CURRENT_COLOR = (40, 200, 90), (150, 150, 150), (255, 190, 0)
TRUE_COLOR, ESTIMATE_COLOR, SETPOINT_COLOR = (0, 200, 255), (255, 60, 200), (255, 200, 0)
SENSOR_COLORS = [(60, 140, 255), (255, 120, 40), (80, 220, 120), (220, 80, 220)]

# path -> (view title, [(line name, colour)]): every scalar plot of the replay.
PLOTS: dict[str, tuple[str, list[tuple[str, tuple[int, int, int]]]]] = {
    "plots/x": ("x (m)",
                [("estimate", ESTIMATE_COLOR), ("truth", TRUE_COLOR), ("setpoint", SETPOINT_COLOR)]),
    "plots/y": ("y (m)",
                [("estimate", ESTIMATE_COLOR), ("truth", TRUE_COLOR), ("setpoint", SETPOINT_COLOR)]),
    "plots/z": ("z (m)",
                [("estimate", ESTIMATE_COLOR), ("truth", TRUE_COLOR), ("setpoint", SETPOINT_COLOR)]),
    "plots/yaw": ("yaw (deg, clockwise)",
                  [("estimate", ESTIMATE_COLOR), ("truth", TRUE_COLOR)]),
    "plots/height": ("ToF, height (m)",
                     [("ToF range", (255, 140, 0)), ("Tello height (baro)", (120, 200, 255))]),
    "plots/pid_error": ("PID error (m)",
                        [("x", (230, 80, 80)), ("y", (80, 200, 80)), ("z", (90, 140, 255))]),
    "plots/pid_terms": ("PID terms (rc)",
                        [("x P", (230, 80, 80)), ("x I", (255, 170, 150)), ("x D", (150, 40, 40)),
                         ("y P", (80, 200, 80)), ("y I", (170, 240, 170)), ("y D", (30, 110, 30))]),
    "plots/rc": ("rc sent (-100..100)",
                 [("left/right", (230, 80, 80)), ("forward/back", (80, 200, 80)), ("up/down", (90, 140, 255)),
                  ("yaw", (230, 200, 60))]),
    "plots/battery": ("battery (%)", [("battery", (200, 200, 60))]),
}


def box_strips(b: Box) -> list[np.ndarray]:
    (x0, y0, z0), (x1, y1, z1) = b.min, b.max
    bottom = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0], [x0, y0, z0]])
    top = bottom.copy()
    top[:, 2] = z1
    return [bottom, top, *[np.array([bottom[i], top[i]]) for i in range(4)]]


def _squares(quads: np.ndarray, color: tuple[int, int, int]) -> rr.Mesh3D:
    """Flat squares on the floor from (N, 4, 3) corner quads."""
    n = len(quads)
    tri = np.concatenate([np.array([[0, 1, 2], [0, 2, 3]]) + 4 * i for i in range(n)]) if n else np.zeros((0, 3))
    return rr.Mesh3D(vertex_positions=quads.reshape(-1, 3), triangle_indices=tri.astype(np.uint32),
                     vertex_colors=np.tile(np.array(color, np.uint8), (4 * n, 1)))


def log_room(rec: rr.RecordingStream, grid: Grid) -> None:
    """The static scene: walls, geofence, keep-out boxes, sensors, and the markers as printed squares."""
    room = Box((0.0, 0.0, 0.0), (grid.room.size[0], grid.room.size[1], grid.room.ceiling))
    rec.log("room/walls", rr.LineStrips3D(box_strips(room), colors=(90, 90, 110)), static=True)
    rec.log("room/geofence", rr.LineStrips3D(box_strips(grid.geofence), colors=(220, 60, 60)), static=True)
    if grid.keep_out:
        rec.log("room/keep_out", rr.LineStrips3D([s for b in grid.keep_out for s in box_strips(b)],
                                                 colors=(255, 120, 0)), static=True)
    sensors = grid.room.sensors
    rec.log("room/sensors", rr.Points3D(grid.sensor_positions(), radii=0.08,
                                        colors=[SENSOR_COLORS[i % len(SENSOR_COLORS)] for i in range(len(sensors))],
                                        labels=[f"sensor {s.id}" for s in sensors]), static=True)
    size = grid.aruco.marker_size
    black = np.array([marker_corners(m, size) for m in grid.aruco.markers]) + np.array([0, 0, 0.002], np.float32)
    paper = np.array([marker_corners(m, size * 1.5) for m in grid.aruco.markers])
    rec.log("room/floor/paper", _squares(paper, (225, 225, 225)), static=True)
    rec.log("room/floor/markers", _squares(black, (20, 20, 20)), static=True)
    # The drone's body, drawn under each pose's transform: a flat box and an arrow forward (body +x).
    for name, color in (("true", TRUE_COLOR), ("estimate", ESTIMATE_COLOR)):
        rec.log(f"room/drone/{name}/body", rr.Boxes3D(half_sizes=[[0.09, 0.09, 0.02]], colors=color,
                                                      labels=[name], show_labels=False), static=True)
        rec.log(f"room/drone/{name}/heading", rr.Arrows3D(origins=[[0, 0, 0]], vectors=[[0.25, 0, 0]],
                                                         colors=color), static=True)


def quaternion_xyzw(yaw_deg: np.ndarray) -> np.ndarray:
    """Rotation about +z for Tello yaws (clockwise seen from above, so -yaw about +z)."""
    half = -np.radians(np.asarray(yaw_deg, float)) / 2
    z = np.zeros_like(half)
    return np.column_stack([z, z, np.sin(half), np.cos(half)])


def footprint(body_xyz, yaw_deg: float, pitch_deg: float, roll_deg: float, intrinsics,
              camera_offset, image_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray] | None:
    """The floor quad the downward camera sees, and its optical centre, or None if a ray misses the floor."""
    w, h = image_wh
    k = intrinsics
    pix = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    rays = np.column_stack([(pix[:, 0] - k.cx) / k.fx, (pix[:, 1] - k.cy) / k.fy, np.ones(4)])
    d = (body_to_room_rotation(yaw_deg, pitch_deg, roll_deg) @ CAMERA_TO_BODY @ rays.T).T
    c = camera_position(np.asarray(body_xyz, float), yaw_deg, pitch_deg, roll_deg, camera_offset)
    if c[2] <= 0 or np.any(d[:, 2] >= -1e-6):
        return None
    return c + d * (-c[2] / d[:, 2])[:, None], c


def log_plot_styles(rec: rr.RecordingStream) -> None:
    for path, (_, lines) in PLOTS.items():
        rec.log(path, rr.SeriesLines(names=[n for n, _ in lines], colors=[c for _, c in lines]), static=True)


def blueprint(sensor_ids: list[int] | None = None, look_at: tuple[float, float, float] | None = None) -> rrb.Blueprint:
    """`look_at`: where the 3-D view's eye looks (the middle of the grid), from behind and above."""
    sensor_ids = sensor_ids or []
    plots = [rrb.TimeSeriesView(origin=f"/{path}", name=title, plot_legend=rrb.PlotLegend(corner="LeftTop"))
             for path, (title, _) in PLOTS.items()]
    csi = [rrb.TensorView(origin=f"/csi/sensor_{s}", name=f"CSI sensor {s}, last capture: |H|, subcarrier x frame",
                          scalar_mapping=rrb.TensorScalarMapping(colormap="Viridis"),
                          slice_selection=rrb.TensorSliceSelection(width=0, height=1), view_fit="Fill")
           for s in sensor_ids]
    left = rrb.Vertical(
        rrb.Spatial3DView(origin="/room", name="Room (m): true (cyan) and estimated (magenta) drone, camera footprint",
                          eye_controls=None if look_at is None else rrb.EyeControls3D(
                              position=(look_at[0] - 3.2, look_at[1] - 4.4, look_at[2] + 3.4), look_target=look_at,
                              eye_up=(0, 0, 1))),
        rrb.StateTimelineView(origin="/mission", name="Mission state"),
        rrb.TextLogView(origin="/log", name="Events (click one to jump there)"),
        row_shares=[5, 1, 2])
    middle = rrb.Vertical(
        rrb.Spatial2DView(origin="/camera", name="Downward camera: detected markers and ids"),
        *csi, row_shares=[3.0] + [1.0] * len(csi) if csi else None)
    return rrb.Blueprint(
        rrb.Horizontal(left, middle, rrb.Grid(*plots, grid_columns=2, name="Telemetry"), column_shares=[4, 3, 4]),
        rrb.TimePanel(timeline=TIMELINE, playback_speed=PLAYBACK_SPEED, play_state="playing", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )
