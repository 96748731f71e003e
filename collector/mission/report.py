"""What a flight segment did, counted as it flies (`MissionStats`) and summed up for meta.json (`summary`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from collector.mission.capture import CLIENT_COUNTS, PointCapture


@dataclass
class MissionStats:
    points_done: int = 0
    frames: dict[int, int] = field(default_factory=dict)
    lost: dict[int, int] = field(default_factory=dict)
    recaptures: int = 0
    missing: list[tuple[int, int]] = field(default_factory=list)  # (point_id, sensor_id)
    battery_swaps: int = 0
    recoveries: int = 0
    flight_time_s: float = 0.0
    capture_time_s: float = 0.0
    tour_length_m: float = 0.0
    tour_cost_s: float = 0.0
    tour_lower_bound_s: float = 0.0
    guard_interventions: int = 0
    stale_states: int = 0
    frozen_frames: int = 0  # camera frames identical to the previous one (stalled video), ignored
    transitions: list[tuple[float, str, str, str]] = field(default_factory=list)
    wall_s: float = 0.0
    landing: str = "not flown"  # how the segment ended for the drone: "landed", "emergency stop: <why>", ...
    emergency_stops: list[str] = field(default_factory=list)  # why, each time drone.emergency() was called
    interrupts_while_landing: int = 0  # Ctrl-C that reached the landing (kept landing)
    short: list[tuple[int, int]] = field(default_factory=list)  # (point_id, sensor_id) under min_sensor_share
    early_done: int = 0  # captures whose sensors all said DONE before the last frame could be due
    client: dict[int, dict[str, int]] = field(default_factory=dict)  # sensor id -> summed capture counters
    unknown_dropped: int = 0  # datagrams from addresses that are no sensor's, during this segment

    def add_capture(self, point: PointCapture, missing: list[int], unknown_dropped: int) -> None:
        """Count a saved point: its frames and counters per sensor, the sensors short or missing there."""
        for sid in point.sensor_ids:
            self.frames[sid] = self.frames.get(sid, 0) + point.frames_of(sid)
            total = self.client.setdefault(sid, dict.fromkeys(CLIENT_COUNTS, 0))
            for k, v in point.counts.get(sid, {}).items():
                total[k] += v
        self.missing += [(point.point_id, sid) for sid in missing]
        self.short += [(point.point_id, sid) for sid in point.short]
        self.early_done += point.early
        self.unknown_dropped += unknown_dropped


class LabelErrors:
    """How far each saved frame's pose label lies from the truth (simulator only: a real flight has none)."""

    def __init__(self) -> None:
        self._xy: list[np.ndarray] = []
        self._z: list[np.ndarray] = []

    def add(self, labels: dict[str, np.ndarray]) -> None:
        ok = labels["pose_valid"] & np.isfinite(labels["true_x"])
        if ok.any():
            self._xy.append(np.hypot(labels["pose_x"][ok] - labels["true_x"][ok],
                                     labels["pose_y"][ok] - labels["true_y"][ok]))
            self._z.append(np.abs(labels["pose_z"][ok] - labels["true_z"][ok]))

    def quantiles(self) -> dict[str, float]:
        exy = np.concatenate(self._xy) if self._xy else np.zeros(0)
        ez = np.concatenate(self._z) if self._z else np.zeros(0)

        def q(e: np.ndarray, p: float) -> float:
            return float(np.percentile(e, p)) if e.size else float("nan")  # nan: no truth (real drone)

        return {"label_error_xy_median_m": q(exy, 50), "label_error_xy_p95_m": q(exy, 95),
                "label_error_z_median_m": q(ez, 50), "label_error_z_p95_m": q(ez, 95)}


def summary(s: MissionStats, label_errors: LabelErrors, points_total: int, points_left: int) -> dict:
    """The segment's figures, as `collect` prints them and meta.json keeps them (see `json_safe`)."""
    return {
        "points_done": s.points_done, "points_total": points_total, "points_left": points_left,
        "frames_per_sensor": {str(k): v for k, v in sorted(s.frames.items())},
        "lost_per_sensor": {str(k): v for k, v in sorted(s.lost.items())},
        "recaptures": s.recaptures, "missing_sensor_points": len(s.missing), "battery_swaps": s.battery_swaps,
        "recoveries": s.recoveries, "flight_time_s": round(s.flight_time_s, 1),
        "capture_time_s": round(s.capture_time_s, 1), "tour_length_m": round(s.tour_length_m, 1),
        "tour_cost_s": round(s.tour_cost_s, 1), "tour_lower_bound_s": round(s.tour_lower_bound_s, 1),
        "guard_interventions": s.guard_interventions, "stale_states": s.stale_states,
        "frozen_frames": s.frozen_frames, "short_sensor_points": len(s.short), "early_done": s.early_done,
        "unknown_dropped": s.unknown_dropped,
        "client_per_sensor": {str(k): v for k, v in sorted(s.client.items())},
        "landing": s.landing, "emergency_stops": list(s.emergency_stops),
        "interrupts_while_landing": s.interrupts_while_landing,
        **label_errors.quantiles(),
    }


def json_safe(summary: dict) -> dict:
    """meta.json is strict JSON: a segment without a labelled capture (a real flight has no truth, a resumed
    complete run captures nothing) has NaN label errors, which must be written as null, not fail the write."""
    return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in summary.items()}
