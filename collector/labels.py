"""Labelling captured frames with the pose the drone had when each frame arrived (pure, no I/O).

During a capture the mission records the pose estimate at every control step. Each CSI frame
gets the estimate interpolated at its host receive time, a flag saying whether the drone was
within tolerance of the target then, and (simulator only) the true position for checking the
labels themselves.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from collector.frames import wrap_deg


@dataclass
class PoseTrack:
    """Pose samples taken while holding over a point."""

    t: list[float] = field(default_factory=list)
    xyz: list[tuple[float, float, float]] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    valid: list[bool] = field(default_factory=list)
    in_tol: list[bool] = field(default_factory=list)
    truth: list[tuple[float, float, float]] = field(default_factory=list)

    def add(self, t: float, xyz, yaw: float, valid: bool, in_tol: bool, truth=None) -> None:
        self.t.append(t)
        self.xyz.append(tuple(xyz))
        self.yaw.append(yaw)
        self.valid.append(bool(valid))
        self.in_tol.append(bool(in_tol))
        self.truth.append(tuple(truth) if truth is not None else (np.nan, np.nan, np.nan))

    def __len__(self) -> int:
        return len(self.t)


def label_frames(host_times: np.ndarray, track: PoseTrack) -> dict[str, np.ndarray]:
    """Per-frame labels at the given receive times: pose_x/y/z/yaw, pose_valid, in_tolerance, true_x/y/z.

    A frame is labelled from the track samples around it: positions are interpolated between
    the two neighbouring samples; it is valid and in tolerance only if both neighbours were.
    Frames outside the track's time span are not valid (no extrapolation).
    """
    ht = np.asarray(host_times, dtype=float)
    n = len(ht)
    out = {k: np.full(n, np.nan) for k in ("pose_x", "pose_y", "pose_z", "pose_yaw", "true_x", "true_y", "true_z")}
    out["pose_valid"] = np.zeros(n, dtype=bool)
    out["in_tolerance"] = np.zeros(n, dtype=bool)
    if len(track) == 0 or n == 0:
        return out
    t = np.asarray(track.t, dtype=float)
    xyz = np.asarray(track.xyz, dtype=float)
    truth = np.asarray(track.truth, dtype=float)
    yaw = np.unwrap(np.radians(np.asarray(track.yaw, dtype=float)))
    valid = np.asarray(track.valid, dtype=bool)
    in_tol = np.asarray(track.in_tol, dtype=bool)
    for k, axis in enumerate("xyz"):
        out[f"pose_{axis}"] = np.interp(ht, t, xyz[:, k])
        out[f"true_{axis}"] = np.interp(ht, t, truth[:, k])
    out["pose_yaw"] = wrap_deg(np.degrees(np.interp(ht, t, yaw)))
    hi = np.clip(np.searchsorted(t, ht, side="left"), 0, len(t) - 1)
    lo = np.clip(hi - 1, 0, len(t) - 1)
    exact = t[hi] == ht
    lo = np.where(exact, hi, lo)
    inside = (ht >= t[0]) & (ht <= t[-1])
    out["pose_valid"] = inside & valid[lo] & valid[hi] & np.isfinite(out["pose_x"])
    out["in_tolerance"] = out["pose_valid"] & in_tol[lo] & in_tol[hi]
    return out
