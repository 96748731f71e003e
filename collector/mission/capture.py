"""How one grid point is captured: when the sensors' DONE counts, which attempt of each sensor is kept, when a
short sensor is retried, when the whole point is captured again, and which sensors are recorded missing.

The mission owns the loop (`Mission._capture`: start, poll between its hold steps, stop); a `PointCapture`
takes each attempt's result and says what comes next. It never touches the drone or the sensors.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from collector.labels import PoseTrack, label_frames
from collector.recording.capture import frame_problems

if TYPE_CHECKING:
    from collector.csi.frame import CsiFrame
    from collector.grid import Capture
    from collector.mission.settings import MissionSettings
    from collector.ports import CaptureResult

# Per sensor, summed over a point's capture attempts into meta.json (the client's SensorStats, then the frames
# the recorder could not store: a header value that does not fit its column, from a spoofed or broken line).
CLIENT_COUNTS = ("bad", "duplicates", "reordered", "lost", "start_resends", "out_of_range")


class Next(enum.Enum):
    RETRY = "retry"  # some sensors delivered too few frames: capture again, keeping each sensor's best
    RECAPTURE = "recapture"  # too many frames out of tolerance: start the point over
    SAVE = "save"


class PointCapture:
    """The attempts at one point: each sensor's best frames, the counters, the labels of what is kept."""

    def __init__(self, point_id: int, capture: Capture, sensor_ids: list[int], settings: MissionSettings,
                 event: Callable[[str], None]):
        self.point_id, self.sensor_ids, self.s, self._event = point_id, sensor_ids, settings, event
        self.expected, self.rate_hz = capture.frames, capture.rate_hz
        self.timeout = settings.capture_timeout_factor * self.expected / self.rate_hz + 2.0
        # No sensor can have sent every frame before the last one is due: a DONE from all of them earlier
        # is forged or stray (a datagram from a sensor's own address), and must not cut the capture short.
        self.earliest = 0.9 * (self.expected - 1) / self.rate_hz  # (10 %: a sensor's clock may run a little fast)
        self.attempt = self.retries = self.early = 0
        self.best: dict[int, list[CsiFrame]] = {}
        self.counts: dict[int, dict[str, int]] = {}
        self.track = PoseTrack()
        self.short: list[int] = []
        self.frames: list[CsiFrame] = []
        self.labels: dict[str, np.ndarray] = {}
        self._noted = False

    def started(self) -> None:
        """A new attempt began (its early-DONE note is its own)."""
        self._noted = False

    def done_counts(self, elapsed: float) -> bool:
        """Every sensor said DONE `elapsed` s into the attempt: end it, or (too early to be true) hold on."""
        if elapsed >= self.earliest + (self.s.early_done_hold_s if self._noted else 0.0):
            return True
        if not self._noted:
            self._noted, self.early = True, self.early + 1
            self._event(f"point {self.point_id}: every sensor said DONE {elapsed:.1f} s into a "
                        f"{self.earliest:.1f} s capture; ignored, holding on")
        return False

    def take(self, result: CaptureResult) -> dict[int, int]:
        """Count an attempt's frames and keep each sensor's best; returns the frames lost per sensor."""
        lost = {}
        for sid, frames in result.frames.items():
            good = [f for f, problem in zip(frames, frame_problems(frames), strict=True) if problem is None]
            st = result.stats.get(sid)
            c = self.counts.setdefault(sid, dict.fromkeys(CLIENT_COUNTS, 0))
            c["out_of_range"] += len(frames) - len(good)
            for k in CLIENT_COUNTS[:-1]:
                c[k] += getattr(st, k, 0) or 0
            if len(good) > self.frames_of(sid):
                self.best[sid] = good  # keep each sensor's best attempt
            lost[sid] = getattr(st, "lost", 0) or 0
        return lost

    def next(self) -> Next:
        """After `take`: retry the short sensors, capture the point again, or save what was kept."""
        self.short = [sid for sid in self.sensor_ids if self.frames_of(sid) < self.s.min_sensor_share * self.expected]
        if self.short and self.retries < self.s.sensor_retries:
            self.retries += 1
            self._event(f"point {self.point_id}: sensors {self.short} delivered too few frames; retry {self.retries}")
            return Next.RETRY
        self.frames = [f for sid in sorted(self.best) for f in self.best[sid]]
        self.labels = label_frames(np.array([f.host_time for f in self.frames]), self.track)
        out_share = 1.0 - float(np.mean(self.labels["in_tolerance"])) if self.frames else 1.0
        if out_share > self.s.max_out_of_tolerance and self.attempt < self.s.max_recaptures:
            self.attempt += 1
            self._event(f"point {self.point_id}: {out_share:.0%} of frames out of tolerance; re-capture")
            self.best, self.retries = {}, 0
            self.track = PoseTrack()
            return Next.RECAPTURE
        return Next.SAVE

    def frames_of(self, sid: int) -> int:
        return len(self.best.get(sid, []))

    def missing(self) -> list[int]:
        """Sensors still under `missing_below_share` of the frames after the retries."""
        return [sid for sid in self.sensor_ids if self.frames_of(sid) < self.s.missing_below_share * self.expected]

    def info(self, unknown_dropped: int) -> dict:
        """What meta.json keeps of this point's capture (docs/recording-format.md, `progress.captures`)."""
        return {"expected_frames": self.expected, "frames": {str(sid): self.frames_of(sid) for sid in self.sensor_ids},
                "short_sensors": self.short, "early_done": self.early, "unknown_dropped": unknown_dropped,
                "sensors": {str(sid): self.counts.get(sid, dict.fromkeys(CLIENT_COUNTS, 0))
                            for sid in self.sensor_ids}}

    def amplitudes(self) -> dict[int, np.ndarray]:
        """|CSI| of the kept frames per sensor, for the flight log."""
        return {sid: np.abs(np.array([f.csi for f in fr])) for sid, fr in self.best.items() if fr}

    def outcome(self) -> str:
        """A short line for the log: frames per sensor, and which sensors were missing or short."""
        missing = self.missing()
        note = (f"; sensors {missing} recorded missing" if missing
                else f"; sensors {self.short} short" if self.short else "")
        got = ", ".join(f"{sid}: {self.frames_of(sid)}" for sid in self.sensor_ids)
        return f"frames per sensor, of {self.expected}: {got}{note}"
