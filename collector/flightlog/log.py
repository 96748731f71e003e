"""`FlightLog`: the control loop's side of the flight log (rerun-sdk 0.41).

The control thread only appends numbers to column buffers and hands whole batches (every `BATCH_S`
simulated or `BATCH_WALL_S` wall seconds, whichever comes first) to the writer thread,
which sends them with `rr.send_columns` and does everything slow there: JPEG, marker outlines,
camera footprint, trails. See `writer.py` for what happens when the SDK or the disk fails.

A resumed run's segment (`flight.2.rrd`...) keeps the recording id and starts its timeline where the
previous segment ended (plus a gap), so all segments open as one recording on one timeline.
"""

from __future__ import annotations

import functools
import logging
import math
import time
import uuid
from collections import deque
from pathlib import Path

import numpy as np
import rerun as rr

from collector.flightlog import scene
from collector.flightlog.replay import next_rrd_path, segment_number, segments
from collector.flightlog.scene import CURRENT_COLOR, DONE_COLOR, TIMELINE, TODO_COLOR
from collector.flightlog.writer import LogWriter
from collector.grid import Grid, Target

log = logging.getLogger("ciuav.flightlog")
SEGMENT_GAP_S = 10.0  # between one segment's last sample and the next segment's first, on the timeline
_NAN = float("nan")
_ABANDONED: list = []  # streams whose sink hung: kept alive, never disconnected from the main thread


def _never_raises(method):
    """A bug or bad value in the flight log must not end a flight: the log stops, the flight goes on."""

    @functools.wraps(method)
    def guarded(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except Exception as e:  # noqa: BLE001
            if self._writer is not None:
                self._writer.stop(f"{method.__name__}: {type(e).__name__}: {e}")
            self.enabled = False
            return None

    return guarded


def previous_end_s(run_dir: Path, before: Path) -> float:
    """Where the segments already in `run_dir` end on the flight timeline (0 without any)."""
    from rerun.chunk import RrdReader

    end = None
    for p in segments(run_dir):
        if p == before:
            break
        try:
            for chunk in RrdReader(p).stream().filter(content="/flight/segment", is_static=False):
                col = chunk.to_record_batch().column(TIMELINE)
                end = max(end or 0.0, max(v.value / 1e9 for v in col))
        except Exception as e:  # noqa: BLE001 - an unreadable old segment must not stop a resume
            log.warning("could not read where %s ends (%s): its timeline may overlap this one", p, e)
    return 0.0 if end is None else end + SEGMENT_GAP_S


class FlightLog:
    """Writes one flight segment; `viewer=True` also streams it to a spawned viewer."""

    BATCH_S = 60.0  # simulated seconds of samples per send_columns batch (each batch: a chunk per entity)
    BATCH_WALL_S = 2.0  # ... or this much wall time, so a live viewer lags little in real time
    SAMPLE_PERIOD_S = 0.25  # poses and plots
    CAMERA_PERIOD_S = 2.0
    TRAIL_LEN = 120  # points, one per TRAIL_STEP_S: the last two minutes
    TRAIL_STEP_S = 1.0
    TRAIL_PERIOD_S = 5.0
    WATCHDOG_S = 10.0  # the writer stuck in the SDK this long: stop logging
    CLOSE_TIMEOUT_S = 10.0  # the most the end of a flight waits for the log
    FLUSH_EVERY_S = 5.0  # wall seconds between flushes: how soon a failed sink is noticed (each flush cuts chunks)

    def __init__(self, run_dir: Path, recording_id: str | None = None, viewer: bool = False, enabled: bool = True,
                 *, queue_size: int = 128):
        self.path = next_rrd_path(run_dir)
        self.segment = segment_number(self.path)
        self.recording_id = recording_id or str(uuid.uuid4())
        self.enabled = enabled
        self.offset = previous_end_s(run_dir, self.path) if enabled and self.segment > 1 else 0.0
        self.rec = rr.RecordingStream("ciuav_flight", recording_id=self.recording_id)
        self._writer: LogWriter | None = None
        self._cols: dict[str, tuple[list, list]] = {}
        self._batch_t0: float | None = None
        self._batch_wall = time.monotonic()
        self._last: dict[str, float] = {}
        self._estimate: tuple | None = None
        self._t_last: float | None = None
        self._targets: list[Target] = []
        self._done: set[int] = set()
        self._trail: dict[str, deque] = {"true": deque(maxlen=self.TRAIL_LEN), "estimate": deque(maxlen=self.TRAIL_LEN)}
        self._detector = self._intrinsics = None
        self._camera_offset = (0.0, 0.0, 0.0)
        if enabled:
            self._writer = LogWriter(lambda timeout: self.rec.flush(timeout_sec=timeout), finish=self.rec.disconnect,
                                     path=self.path, maxsize=queue_size, watchdog_s=self.WATCHDOG_S,
                                     flush_every_s=self.FLUSH_EVERY_S)
            self._writer.submit(self._open_sinks, viewer)

    # -- health --------------------------------------------------------------------------------

    @property
    def dropped(self) -> int:
        """Batches of telemetry not written (writer behind, or logging stopped after an error)."""
        return self._writer.dropped if self._writer else 0

    @property
    def error(self) -> str | None:
        """Why the flight log stopped, if it did."""
        return self._writer.error if self._writer else None

    def _submit(self, fn, *args) -> None:
        if self._writer is not None:
            self._writer.submit(fn, *args)

    def _due(self, key: str, t: float, period: float) -> bool:
        if t - self._last.get(key, -math.inf) < period:
            return False
        self._last[key] = t
        return True

    # -- writer-thread side (everything below that touches self.rec runs on the writer thread) ---

    def _open_sinks(self, viewer: bool) -> None:
        sinks = [rr.FileSink(str(self.path))]
        if viewer:
            try:
                rr.spawn(connect=False)
                sinks.append(rr.GrpcSink())
            except Exception as e:  # noqa: BLE001 - no viewer (no display?): the file is still written
                log.warning("could not start the Rerun viewer (%s): writing %s only", e, self.path)
        self.rec.set_sinks(*sinks)
        self.rec.send_property("ciuav", rr.AnyValues(rerun_sdk=rr.__version__, segment=self.segment,
                                                     timeline_offset_s=self.offset))

    def _at(self, t: float) -> None:
        self.rec.set_time(TIMELINE, duration=t + self.offset)

    def _write_static(self, grid: Grid, sensor_ids: list[int], targets: list[Target]) -> None:
        pts = np.array([t.xyz for t in targets]) if targets else np.array([[*grid.room.size, 2.0]]) / 2
        look_at = tuple(float(v) for v in (pts.min(axis=0) + pts.max(axis=0)) / 2)
        self.rec.send_blueprint(scene.blueprint(sensor_ids, look_at), make_active=True, make_default=True)
        scene.log_room(self.rec, grid)
        scene.log_plot_styles(self.rec)

    def _write_batch(self, cols: dict[str, tuple[list, list]]) -> None:
        for path, (ts, rows) in cols.items():
            times = [rr.TimeColumn(TIMELINE, duration=np.asarray(ts) + self.offset)]
            if path.startswith("room/drone/"):
                a = np.asarray(rows, float)
                self.rec.send_columns(path, indexes=times, columns=rr.Transform3D.columns(
                    translation=a[:, :3], quaternion=scene.quaternion_xyzw(a[:, 3])))
                name = path.rsplit("/", 1)[1]
                for t, xyz in zip(ts, a[:, :3], strict=True):  # the whole trail is re-logged: keep it short
                    if self._due(f"trail_point/{name}", t, self.TRAIL_STEP_S):
                        self._trail[name].append(xyz)
                if len(self._trail[name]) > 1 and self._due(f"trail/{name}", ts[-1], self.TRAIL_PERIOD_S):
                    self._at(ts[-1])
                    color = scene.TRUE_COLOR if name == "true" else scene.ESTIMATE_COLOR
                    self.rec.log(f"room/trail/{name}", rr.LineStrips3D([np.array(self._trail[name])], colors=color,
                                                                       radii=0.008))
            else:
                self.rec.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=np.asarray(rows, float)))

    def _write_camera(self, t: float, image: np.ndarray, estimate: tuple | None, attitude: tuple[float, float],
                      found: tuple | None = None) -> None:
        self._at(t)
        self.rec.log("camera/image", rr.Image(image).compress(jpeg_quality=70))
        if found is None:
            found = self._detector.detect_markers(image) if self._detector is not None else ([], [])
        corners, ids = found
        if len(ids):
            strips = [np.vstack([c.reshape(4, 2), c.reshape(4, 2)[:1]]) for c in corners]
            self.rec.log("camera/markers", rr.LineStrips2D(strips, colors=(0, 255, 0), radii=1.0,
                                                           labels=[str(int(i)) for i in ids], show_labels=True))
        else:
            self.rec.log("camera/markers", rr.Clear(recursive=False))
        fp = None
        if estimate is not None and self._intrinsics is not None:
            fp = scene.footprint(estimate[:3], estimate[3], *attitude, self._intrinsics, self._camera_offset,
                                 (image.shape[1], image.shape[0]))
        if fp is None:
            self.rec.log("room/camera_footprint", rr.Clear(recursive=True))
        else:
            quad, centre = fp
            self.rec.log("room/camera_footprint/floor", rr.LineStrips3D([np.vstack([quad, quad[:1]])],
                                                                        colors=(0, 255, 0), radii=0.01))
            self.rec.log("room/camera_footprint/rays", rr.LineStrips3D([[centre, q] for q in quad],
                                                                       colors=(0, 160, 0), radii=0.003))

    def _write_targets(self, t: float, targets: list[Target], done: set[int], current: int | None) -> None:
        self._at(t)
        colors = [CURRENT_COLOR if p.point_id == current else DONE_COLOR if p.point_id in done else TODO_COLOR
                  for p in targets]
        self.rec.log("room/targets", rr.Points3D([p.xyz for p in targets], radii=0.035, colors=colors))

    def _write_event(self, t: float, text: str, level: str, state: str | None) -> None:
        self._at(t)
        self.rec.log("log/events", rr.TextLog(text, level=level))
        if state is not None:
            self.rec.log("mission/state", rr.StateChange(state=state))

    def _write_capture(self, t: float, amplitudes: dict[int, np.ndarray]) -> None:
        self._at(t)
        for sid, amp in amplitudes.items():
            if amp.size:
                lo, hi = (float(v) for v in np.nanpercentile(amp, [2, 98]))  # an outlier must not wash it out
                self.rec.log(f"csi/sensor_{sid}", rr.Tensor(amp.astype(np.float16), dim_names=("frame", "subcarrier"),
                                                            value_range=(lo, max(hi, lo + 1e-6))))

    # -- control-thread side: cheap, never blocks ----------------------------------------------

    def _add(self, path: str, t: float, row) -> None:
        ts, rows = self._cols.setdefault(path, ([], []))
        ts.append(t)
        rows.append(row)

    def _flush_batch(self, t: float | None = None) -> None:
        if self._cols:
            last = max(ts[-1] for ts, _ in self._cols.values())
            self._add("flight/segment", last, [float(self.segment)])  # where this segment ends, for a resume
            cols, self._cols = self._cols, {}
            self._submit(self._write_batch, cols)
        self._batch_t0, self._batch_wall = t, time.monotonic()

    @_never_raises
    def log_setup(self, grid: Grid, targets: list[Target], done: set[int], *, profile=None,
                  start: tuple[float, float, float, float] | None = None) -> None:
        """The static scene; `profile` (the drone's) for the camera footprint; `start`: the true pose
        before take-off (simulator), so the drone is on its pad from the first frame."""
        if not self.enabled:
            return
        from collector.vision import MarkerDetector  # its own detector: the writer thread re-finds the outlines

        self._detector = MarkerDetector(grid.aruco)
        if profile is not None:
            self._intrinsics, self._camera_offset = profile.camera, profile.camera_offset
        self._submit(self._write_static, grid, [s.id for s in grid.room.sensors], list(targets))
        self.log_targets(0.0, targets, done)
        self.log_event(0.0, f"flight segment {self.segment} starts at {self.offset:.0f} s on {TIMELINE}", "INFO")
        if start is not None:
            self._add("room/drone/true", 0.0, list(start))
            self._flush_batch()

    @_never_raises
    def log_targets(self, t: float, targets: list[Target], done: set[int], current: int | None = None) -> None:
        if not self.enabled:
            return
        self._targets, self._done = list(targets), set(done)
        self._submit(self._write_targets, t, self._targets, set(self._done), current)

    @_never_raises
    def log_step(self, t: float, *, estimate: tuple | None, truth: tuple | None,
                 setpoint: tuple | None, image: np.ndarray | None, attitude: tuple[float, float],
                 series: dict[str, list[float]]) -> None:
        """One control step. estimate/truth/setpoint: (x, y, z, yaw_deg) or None; series: plot name
        (`scene.PLOTS` without "plots/") -> values in the order of that plot's lines."""
        if not self.enabled:
            return
        self._t_last = t
        if estimate is not None:
            self._estimate = estimate
        if image is not None and self._due("camera", t, self.CAMERA_PERIOD_S):
            from collector.vision import markers_found_in  # (lazy, as the detector: OpenCV only when logging video)

            # the markers the estimator found in this image, if it searched it (else the writer searches)
            self._submit(self._write_camera, t, image, self._estimate if estimate is not None else None, attitude,
                         markers_found_in(image))
        if self._due("sample", t, self.SAMPLE_PERIOD_S):
            est = estimate or (_NAN,) * 4
            tru = truth or (_NAN,) * 4
            sp = setpoint or (_NAN,) * 4
            if estimate is not None:
                self._add("room/drone/estimate", t, list(estimate))
            if truth is not None:
                self._add("room/drone/true", t, list(truth))
            for i, axis in enumerate(("x", "y", "z")):
                self._add(f"plots/{axis}", t, [est[i], tru[i], sp[i]])
            self._add("plots/yaw", t, [est[3], tru[3]])
            for name, values in series.items():
                self._add(f"plots/{name}", t, [float(v) for v in values])
        if self._batch_t0 is None:
            self._batch_t0 = t
        if t - self._batch_t0 >= self.BATCH_S or time.monotonic() - self._batch_wall >= self.BATCH_WALL_S:
            self._flush_batch(t)

    @_never_raises
    def log_event(self, t: float, text: str, level: str = "INFO", state: str | None = None) -> None:
        """A state-machine event; `state` (the state entered) also goes to the state timeline."""
        if not self.enabled:
            return
        self._submit(self._write_event, t, text, level, state)

    @_never_raises
    def log_capture(self, t: float, point_id: int, amplitudes: dict[int, np.ndarray]) -> None:
        """Per sensor, CSI amplitude of every frame of the capture (frame x subcarrier)."""
        if not self.enabled:
            return
        self._done.add(point_id)  # green now, not left "current" after the last point
        self._submit(self._write_targets, t, self._targets, set(self._done), None)
        self._submit(self._write_capture, t, amplitudes)
        self.log_event(t, f"captured point {point_id}: " + ", ".join(
            f"sensor {s}: {len(a)} frames" for s, a in sorted(amplitudes.items())))

    def close(self, timeout_s: float | None = None) -> None:
        """Write what is left and close the file, waiting at most `timeout_s`; never raises."""
        if self._writer is None:
            return
        if self._t_last is not None:  # a gap, so a resumed segment's plot lines do not join this one's
            for path, (_, lines) in scene.PLOTS.items():
                self._add(path, self._t_last + 1e-3, [_NAN] * len(lines))
        self._flush_batch()
        ok = self._writer.close(self.CLOSE_TIMEOUT_S if timeout_s is None else timeout_s)
        if self._writer.stuck:  # Rerun's exit hook and a collected stream flush their sinks: not the stuck one
            rr.unregister_shutdown()
            _ABANDONED.append(self.rec)
        if self.dropped or not ok:
            log.warning("flight log %s: %d telemetry batches dropped%s", self.path, self.dropped,
                        f"; stopped: {self.error}" if self.error else "")

    def report(self) -> dict | None:
        """For meta.json when something went wrong: {segment: {dropped_batches, stopped}}, else None."""
        if not (self.dropped or self.error):
            return None
        return {str(self.segment): {"file": self.path.name, "dropped_batches": self.dropped, "stopped": self.error}}
