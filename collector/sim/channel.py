"""Geometric multipath channel of a box room: the drone -> sensor response on the 52 LLTF subcarriers.

Image method, first order: line of sight, one specular reflection on each of the 6 surfaces (walls,
floor, ceiling) and one bounce off each static point scatterer. Each path p has a complex gain a_p
(Friis free-space loss, reflection loss, antenna gains at both ends) and a delay tau_p, and

    H(f_k) = sum_p a_p(f_k) exp(-j 2 pi f_k tau_p).

Friis loss is lambda / (4 pi L), so a_p(f_k) = a_p(f_c) * f_c / f_k for every path alike: the
frequency factor is applied once after the sum. The sum over subcarriers runs as a recurrence
(z <- z * exp(-j 2 pi df tau)) instead of 52 complex exponentials per path, which is what makes
hundreds of thousands of responses per second possible in pure numpy. For the few positions of one
simulated step (up to `_DIRECT_MAX`) the recurrence's 104 small numpy calls cost more than the work:
there every phase is computed at once and turned into cos/sin in float32 (vectorised in numpy).

Units: metres, seconds, Hz; H is the amplitude ratio received / transmitted field (|H|^2 = path gain).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SPEED_OF_LIGHT = 299_792_458.0
SUBCARRIER_SPACING_HZ = 312_500.0
N_SUBCARRIERS = 52
_SUBCARRIER_INDEX = np.r_[np.arange(-26, 0), np.arange(1, 27)]
_SUBCARRIER_OFFSET = (_SUBCARRIER_INDEX + 26).astype(np.float32)  # spacings above the lowest subcarrier
N_SURFACES = 6  # x = 0, x = Lx, y = 0, y = Ly, floor z = 0, ceiling z = H
_DIRECT_MAX = 32  # up to this many positions the subcarrier sum uses one exponential instead of the recurrence
_CHUNK = 4096  # drone positions per block: keeps the (paths, chunk) working arrays in cache


def centre_frequency_hz(channel: int) -> float:
    """Centre of a 2.4 GHz WiFi channel 1..13 (2407 + 5 ch MHz)."""
    if not 1 <= int(channel) <= 13:
        raise ValueError(f"WiFi channel must be 1..13, got {channel!r}")
    return (2407.0 + 5.0 * int(channel)) * 1e6


def subcarrier_frequencies_hz(channel: int) -> np.ndarray:
    """Frequencies of the 52 LLTF subcarriers -26..-1, +1..+26 (the order of CsiFrame.csi)."""
    return centre_frequency_hz(channel) + SUBCARRIER_SPACING_HZ * _SUBCARRIER_INDEX


@dataclass(frozen=True)
class Antennas:
    """Direction-dependent power gains: a patch-like sensor and a weakly directive drone antenna."""

    sensor_peak_dbi: float = 3.0
    sensor_exponent: float = 1.5  # power pattern cos^n(angle off boresight) in the front half-space
    sensor_back_db: float = -15.0  # floor of the pattern (back lobe), relative to the peak
    drone_vertical_dip: float = 0.5  # drone power gain 1 - dip * u_z^2: a weak vertical null (dipole-like)

    def sensor_amplitude(self, cos_off_boresight: np.ndarray) -> np.ndarray:
        floor = 10.0 ** (self.sensor_back_db / 10.0)
        power = np.maximum(np.minimum(np.maximum(cos_off_boresight, 0.0), 1.0) ** self.sensor_exponent, floor)
        return np.sqrt(power * 10.0 ** (self.sensor_peak_dbi / 10.0))

    def drone_amplitude(self, uz: np.ndarray) -> np.ndarray:
        return np.sqrt(1.0 - self.drone_vertical_dip * uz * uz)


@dataclass(frozen=True)
class Room:
    """A box [0, Lx] x [0, Ly] x [0, H] with lossy surfaces and point scatterers inside."""

    size: tuple[float, float, float]
    reflection_loss_db: tuple[float, ...]  # one per surface, order of N_SURFACES
    scatterers: np.ndarray  # (M, 3) positions
    scatterer_rcs_m2: np.ndarray  # (M,) bistatic radar cross-section

    def __post_init__(self) -> None:
        if len(self.reflection_loss_db) != N_SURFACES:
            raise ValueError(f"reflection_loss_db needs {N_SURFACES} values, got {self.reflection_loss_db!r}")
        if self.scatterers.shape != (len(self.scatterer_rcs_m2), 3):
            raise ValueError(f"scatterers must be (M, 3) with M = len(rcs), got {self.scatterers.shape}")

    @property
    def n_paths(self) -> int:
        return 1 + N_SURFACES + len(self.scatterers)

    def images(self, points: np.ndarray) -> np.ndarray:
        """Mirror images of points (..., 3) in the 6 surfaces: (..., 6, 3)."""
        lx, ly, h = self.size
        img = np.repeat(points[..., None, :], N_SURFACES, axis=-2)
        for s, (axis, wall) in enumerate(((0, 0.0), (0, lx), (1, 0.0), (1, ly), (2, 0.0), (2, h))):
            img[..., s, axis] = 2.0 * wall - points[..., axis]
        return img

    def check_inside(self, points: np.ndarray, what: str) -> None:
        if ((points >= 0.0) & (points <= self.size)).all():  # NaN fails both comparisons
            return
        lo, hi = points.min(axis=0), points.max(axis=0)
        if np.any(lo < 0.0) or np.any(hi > np.asarray(self.size)) or not np.all(np.isfinite(points)):
            raise ValueError(f"{what} must lie inside the room 0..{self.size}, got range {lo} .. {hi}")


_COEFFICIENTS: dict[tuple[int, bytes], tuple[Room, tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}


def _path_coefficients(room: Room, sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per path p and axis: the path's source point is sign[p] * drone + offset[p]; `toward` is where the
    drone sends (sensor, its mirror images, the scatterer). All (P, 3). Kept per room and sensor: a simulated
    sensor asks for them once per step."""
    key = (id(room), np.asarray(sensor, float).tobytes())
    hit = _COEFFICIENTS.get(key)
    if hit is not None and hit[0] is room:
        return hit[1]
    if len(_COEFFICIENTS) > 64:
        _COEFFICIENTS.clear()
    coefficients = _compute_coefficients(room, sensor)
    _COEFFICIENTS[key] = (room, coefficients)
    return coefficients


def _compute_coefficients(room: Room, sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lx, ly, h = room.size
    m = len(room.scatterers)
    sign = np.ones((room.n_paths, 3))
    offset = np.zeros((room.n_paths, 3))
    for s, (axis, wall) in enumerate(((0, 0.0), (0, lx), (1, 0.0), (1, ly), (2, 0.0), (2, h))):
        sign[1 + s, axis] = -1.0
        offset[1 + s, axis] = 2.0 * wall
    sign[1 + N_SURFACES:] = 0.0
    offset[1 + N_SURFACES:] = room.scatterers
    toward = np.concatenate([sensor[None, :], room.images(sensor), room.scatterers.reshape(m, 3)], axis=0)
    return sign, offset, toward


def path_gains(room: Room, antennas: Antennas, sensor: np.ndarray, facing: np.ndarray, drone: np.ndarray,
               wavelength: float) -> tuple[np.ndarray, np.ndarray]:
    """Complex gains at the centre wavelength and delays of every path, both (n_paths, N) (paths first:
    the layout the subcarrier sum wants). `sensor` (3,), `facing` (3,) unit boresight, `drone` (N, 3).
    Path order: LOS, the 6 surfaces, the scatterers."""
    sign, offset, toward = _path_coefficients(room, sensor)
    arrive = [sign[:, i, None] * drone[None, :, i] + (offset[:, i] - sensor[i])[:, None] for i in range(3)]
    depart = [toward[:, i, None] - drone[None, :, i] for i in range(3)]
    dist_s = np.sqrt(arrive[0] ** 2 + arrive[1] ** 2 + arrive[2] ** 2)
    dist_d = np.sqrt(depart[0] ** 2 + depart[1] ** 2 + depart[2] ** 2)

    first_scatterer = 1 + N_SURFACES
    length = dist_s.copy()
    length[first_scatterer:] += dist_d[first_scatterer:]
    amp = wavelength / (4.0 * np.pi * length)
    # Specular reflection: amplitude loss and a sign flip.
    amp[1:first_scatterer] *= -(10.0 ** (-np.asarray(room.reflection_loss_db) / 20.0))[:, None]
    if len(room.scatterers):
        # Bistatic radar equation: amplitude lambda sqrt(sigma) / ((4 pi)^1.5 d1 d2).
        root_rcs = np.sqrt(room.scatterer_rcs_m2 / (4.0 * np.pi))[:, None]
        amp[first_scatterer:] = wavelength * root_rcs / (
            4.0 * np.pi * dist_d[first_scatterer:] * dist_s[first_scatterer:])
    cos_rx = (arrive[0] * facing[0] + arrive[1] * facing[1] + arrive[2] * facing[2]) / dist_s
    amp *= antennas.sensor_amplitude(cos_rx) * antennas.drone_amplitude(depart[2] / dist_d)
    return amp, length / SPEED_OF_LIGHT


def frequency_response(gains: np.ndarray, delays: np.ndarray, channel: int) -> np.ndarray:
    """H(f_k) = sum_p a_p (f_c / f_k) exp(-j 2 pi f_k tau_p) for (P, N) gains/delays: (N, 52) complex64."""
    fc = centre_frequency_hz(channel)
    f_first = fc - 26 * SUBCARRIER_SPACING_HZ
    if gains.shape[1] <= _DIRECT_MAX:  # a few positions (a step's frames): one float32 cos/sin pass is cheaper
        return _direct_response(gains, delays, fc, f_first, channel)
    # Phases in float64 modulo one cycle, then float32 complex for the cheap recurrence.
    z = (gains * np.exp(-2j * np.pi * np.mod(f_first * delays, 1.0))).astype(np.complex64)
    step = np.exp(-2j * np.pi * (SUBCARRIER_SPACING_HZ * delays)).astype(np.complex64)
    out = np.empty((N_SUBCARRIERS, gains.shape[1]), dtype=np.complex64)
    col = 0
    for k in range(-26, 27):
        if k != 0:
            np.sum(z, axis=0, out=out[col])
            col += 1
        if k != 26:
            z *= step
    out *= (fc / subcarrier_frequencies_hz(channel)).astype(np.float32)[:, None]
    return out.T


def _direct_response(gains: np.ndarray, delays: np.ndarray, fc: float, f_first: float, channel: int) -> np.ndarray:
    """The subcarrier sum with every exponential at once, phases in cycles (float64 modulo one cycle, then
    float32): numpy's float32 cos/sin are vectorised, complex exp is not (5-8x faster for a step's frames)."""
    base = np.mod(f_first * delays, 1.0).astype(np.float32)
    phase = (SUBCARRIER_SPACING_HZ * delays).astype(np.float32)[..., None] * _SUBCARRIER_OFFSET
    phase += base[..., None]
    phase *= np.float32(-2 * np.pi)
    e = np.empty(phase.shape, dtype=np.complex64)
    e.real, e.imag = np.cos(phase), np.sin(phase)
    h = np.einsum("pn,pnk->nk", gains.astype(np.complex64), e)
    h *= (fc / subcarrier_frequencies_hz(channel)).astype(np.float32)
    return h


def channel_response(room: Room, antennas: Antennas, sensor: np.ndarray, facing: np.ndarray,
                     drone: np.ndarray, channel: int, path_factors: np.ndarray | None = None) -> np.ndarray:
    """Drone -> sensor response for N drone positions (N, 3): (N, 52) complex64.

    `path_factors` (N, n_paths) complex multiplies each path (fast fading from the drone body and rotors).
    """
    drone = np.atleast_2d(np.asarray(drone, dtype=float))
    if drone.ndim != 2 or drone.shape[1] != 3:
        raise ValueError(f"drone positions must be (N, 3), got {drone.shape}")
    room.check_inside(drone, "drone positions")
    if path_factors is not None and path_factors.shape != (len(drone), room.n_paths):
        raise ValueError(f"path_factors must be (N, {room.n_paths}), got {path_factors.shape}")
    sensor, facing = np.asarray(sensor, float), np.asarray(facing, float)
    wavelength = SPEED_OF_LIGHT / centre_frequency_hz(channel)
    out = np.empty((len(drone), N_SUBCARRIERS), dtype=np.complex64)
    for lo in range(0, len(drone), _CHUNK):
        gains, delays = path_gains(room, antennas, sensor, facing, drone[lo:lo + _CHUNK], wavelength)
        if path_factors is not None:
            gains = gains * path_factors[lo:lo + _CHUNK].T
        out[lo:lo + _CHUNK] = frequency_response(gains, delays, channel)
    return out
