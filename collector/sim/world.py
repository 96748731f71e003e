"""The simulated CSI world: what each ceiling sensor receives from the drone's echo replies.

`CsiWorld(grid, settings)` holds one session of one room: the multipath geometry (collector.sim.channel),
the per-session drift (scatterers moved a little, per-sensor gain offsets) and the receiver (AGC and
int8 quantisation, collector.sim.agc). Everything that is fixed for a session derives from
(settings.seed, settings.session); fast fading is a deterministic function of time; per-packet noise,
AGC jitter, loss, interference and invalid first words come from the `rng` the caller passes.

Calibration target: docs/paper.md#real-data (real S3 amplitudes 0..36, mean ~13.4, per-frame mean
std ~1 across the room; 1-NN across sessions at 0.2-1 m with gains compensated, much worse without).
`bench/bench_world.py` measures it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from collector.csi.frame import ESP_RADAR, N_LLTF, CsiFrame
from collector.grid import Grid
from collector.sim.agc import AgcSettings, choose_gains, quantise, raw_to_complex
from collector.sim.channel import (
    SUBCARRIER_SPACING_HZ,
    Antennas,
    Room,
    channel_response,
)

_K = np.r_[np.arange(-26, 0), np.arange(1, 27)].astype(np.float32)
DRONE_MAC = "60:60:1f:5a:3c:e1"  # DJI's OUI; the Tello answers the pings
# Seed-stream tags, so each random ingredient has its own stream.
_SCATTERERS, _DRIFT, _SENSOR, _FADING = 1, 2, 3, 4


@dataclass(frozen=True)
class WorldSettings:
    seed: int = 0
    session: int = 0  # one flight session: scatterer drift and sensor gain offsets change with it
    # Link budget and noise
    tx_power_dbm: float = 0.0  # effective radiated power (Tello, body and cable losses): RSSI ~ -57 dBm at 2-3 m
    thermal_noise_dbm: float = -94.0  # -101 dBm over 20 MHz plus a 7 dB noise figure
    estimation_snr_db: float = 27.0  # the CSI estimate's own error (phase noise, EVM), relative to the signal
    # Room
    wall_loss_db: float = 7.0
    floor_loss_db: float = 6.0
    ceiling_loss_db: float = 9.0
    n_scatterers: int = 6
    scatterer_rcs_m2: tuple[float, float] = (0.1, 0.8)  # log-uniform range (furniture, shelves, radiators)
    antennas: Antennas = field(default_factory=Antennas)
    # Fast fading: the drone body and spinning rotors modulate every path a little, packet to packet.
    fading_std: float = 0.04  # rms of the relative complex modulation per path
    fading_components: int = 12
    fading_max_hz: float = 150.0
    # Session drift
    drift_scatterer_m: float = 0.006  # std of each scatterer's displacement per session
    drift_rcs_db: float = 0.3
    drift_sensor_gain_db: float = 0.3  # per-sensor gain offset per session (re-seated antenna, temperature)
    # Packets
    loss_probability: float = 0.02
    first_word_invalid_probability: float = 0.01
    burst_start_probability: float = 0.004  # impulsive narrowband interference (Bluetooth, microwave oven)
    burst_max_frames: int = 5
    burst_power_db: tuple[float, float] = (5.0, 22.0)  # per affected subcarrier, relative to the mean signal
    burst_width: tuple[int, int] = (3, 9)  # subcarriers hit
    random_phase: bool = True  # per-packet common phase and timing offset, as a real receiver sees
    timing_offset_s: float = 50e-9
    agc: AgcSettings = field(default_factory=AgcSettings)

    def __post_init__(self) -> None:
        for name in ("loss_probability", "first_word_invalid_probability", "burst_start_probability"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"WorldSettings.{name} must be in [0, 1], got {v!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and not np.isfinite(v):
                raise ValueError(f"WorldSettings.{f.name} must be finite, got {v!r}")
        for name in ("fading_std", "drift_scatterer_m", "drift_rcs_db", "drift_sensor_gain_db", "timing_offset_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"WorldSettings.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.seed < 0 or self.session < 0:
            raise ValueError(f"WorldSettings.seed and .session must be >= 0, got {self.seed!r}, {self.session!r}")
        if self.n_scatterers < 0 or self.fading_components < 1 or self.burst_max_frames < 1:
            raise ValueError("WorldSettings: n_scatterers >= 0, fading_components >= 1, burst_max_frames >= 1")
        if not 1 <= self.burst_width[0] <= self.burst_width[1] <= N_LLTF:
            raise ValueError(f"WorldSettings.burst_width must be 1 <= lo <= hi <= 52, got {self.burst_width!r}")


def _mean_power(x: np.ndarray) -> np.ndarray:
    """Mean |x|^2 per packet (row), without np.mean's Python wrapper: called per step and sensor."""
    return np.add.reduce(x.real * x.real + x.imag * x.imag, axis=1) / np.float32(x.shape[1])


@dataclass(frozen=True)
class _SensorState:
    position: np.ndarray
    facing: np.ndarray
    gain_offset_db: float
    fading_hz: np.ndarray  # (M,)
    fading_phase: np.ndarray  # (M,)
    fading_mix: np.ndarray  # (M, P) complex
    clock_offset_us: int


def _room(grid: Grid, s: WorldSettings) -> Room:
    """The session's room: scatterers placed from the seed, then moved by this session's drift."""
    lx, ly = grid.room.size
    h = grid.room.ceiling
    base = np.random.default_rng([s.seed, _SCATTERERS])
    pos = base.uniform([0.2, 0.2, 0.1], [lx - 0.2, ly - 0.2, h - 0.1], size=(s.n_scatterers, 3))
    lo, hi = np.log(s.scatterer_rcs_m2[0]), np.log(s.scatterer_rcs_m2[1])
    rcs = np.exp(base.uniform(lo, hi, size=s.n_scatterers))
    drift = np.random.default_rng([s.seed, _DRIFT, s.session])
    pos = np.clip(pos + drift.normal(0.0, s.drift_scatterer_m, pos.shape), 0.0, [lx, ly, h])
    rcs = rcs * 10.0 ** (drift.normal(0.0, s.drift_rcs_db, s.n_scatterers) / 10.0)
    loss = (s.wall_loss_db,) * 4 + (s.floor_loss_db, s.ceiling_loss_db)
    return Room((lx, ly, h), loss, pos, rcs)


class CsiWorld:
    """CSI frames of the drone -> sensor channels for one room and session."""

    def __init__(self, grid: Grid, settings: WorldSettings | None = None):
        self.grid = grid
        self.settings = settings = settings or WorldSettings()
        self.room = _room(grid, settings)
        self.channel = grid.channel
        self._sensors: dict[int, _SensorState] = {}
        for sensor in grid.room.sensors:
            r = np.random.default_rng([settings.seed, _SENSOR, settings.session, sensor.id])
            f = np.random.default_rng([settings.seed, _FADING, settings.session, sensor.id])
            m = settings.fading_components
            mix = (f.standard_normal((m, self.room.n_paths)) + 1j * f.standard_normal((m, self.room.n_paths)))
            self._sensors[sensor.id] = _SensorState(
                np.asarray(sensor.position, float), np.asarray(sensor.facing, float),
                float(r.normal(0.0, settings.drift_sensor_gain_db)),
                f.uniform(0.2, settings.fading_max_hz, m), f.uniform(0.0, 2 * np.pi, m),
                (mix / np.sqrt(2.0 * m)).astype(np.complex64), int(r.integers(0, 2**31)))
        self._last_power: dict[int, float] = {}

    @property
    def sensor_ids(self) -> list[int]:
        return list(self._sensors)

    def _sensor(self, sensor_id: int) -> _SensorState:
        try:
            return self._sensors[sensor_id]
        except KeyError:
            raise ValueError(f"unknown sensor id {sensor_id!r} (grid {self.grid.source} has "
                             f"{sorted(self._sensors)})") from None

    def fading(self, sensor_id: int, times: np.ndarray) -> np.ndarray:
        """Per-path complex factors (N, n_paths) from the drone body and rotors: a function of time only."""
        st = self._sensor(sensor_id)
        t = np.asarray(times, dtype=np.float64)
        phase = (2 * np.pi * np.mod(np.outer(t, st.fading_hz), 1.0) + st.fading_phase).astype(np.float32)
        basis = np.empty(phase.shape, dtype=np.complex64)
        basis.real, basis.imag = np.cos(phase), np.sin(phase)
        out = basis @ (st.fading_mix * np.float32(self.settings.fading_std))
        out += np.float32(1.0)
        return out

    def field(self, sensor_id: int, positions: np.ndarray, times: np.ndarray) -> np.ndarray:
        """Noise-free received field (N, 52) complex64 in sqrt(mW), fast fading included."""
        st = self._sensor(sensor_id)
        h = channel_response(self.room, self.settings.antennas, st.position, st.facing, positions,
                             self.channel, self.fading(sensor_id, times))
        h *= np.float32(10.0 ** ((self.settings.tx_power_dbm + st.gain_offset_db) / 20.0))
        return h

    def frames(self, sensor_id: int, positions: np.ndarray, times: np.ndarray, rng: np.random.Generator,
               previous_power_dbm: float | None = None) -> dict[str, np.ndarray]:
        """N packets (in time order) from drone `positions` (N, 3) at `times` (N,) seconds.

        Returns raw int8 (N, 104) esp-radar order (subcarriers -26..-1, +1..+26, imaginary first), csi
        complex64 (N, 52) = the raw values as I + jQ (NaN where first_word_invalid marks them), agc_gain
        uint8, fft_gain int8, rssi int8, noise_floor int8, first_word_invalid bool, lost bool (values of
        lost packets are filled but never reached the host), power_dbm (the true received power) and
        last_power_dbm (the AGC loop's memory: pass it as `previous_power_dbm` to continue the stream).
        """
        s = self.settings
        positions = np.atleast_2d(np.asarray(positions, dtype=np.float64))
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        n = len(positions)
        if times.shape != (n,):
            raise ValueError(f"times must be ({n},) to match positions {positions.shape}, got {times.shape}")
        x = self.field(sensor_id, positions, times)
        signal_mw = _mean_power(x)
        noise_var = 10.0 ** (s.thermal_noise_dbm / 10.0) + signal_mw * 10.0 ** (-s.estimation_snr_db / 10.0)
        noise = rng.standard_normal((n, 2 * N_LLTF), dtype=np.float32).view(np.complex64)
        x += noise * np.sqrt(noise_var / 2.0).astype(np.float32)[:, None]
        x = self._interference(x, signal_mw, rng)
        power_dbm = 10.0 * np.log10(_mean_power(x))
        if s.random_phase:
            x *= self._receiver_phase(n, rng)

        gains = choose_gains(power_dbm, rng, s.agc, previous_power_dbm)
        raw = quantise(x, gains.gain_db, s.agc)
        invalid = rng.random(n) < s.first_word_invalid_probability
        n_bad = int(invalid.sum())
        raw[invalid, :4] = rng.integers(-128, 128, size=(n_bad, 4), dtype=np.int8)  # garbage, to be ignored
        csi = raw_to_complex(raw)
        csi[invalid, :2] = np.nan
        noise_floor = np.rint(s.thermal_noise_dbm + 0.7 * rng.standard_normal(n)).astype(np.int8)
        return {
            "raw": raw, "csi": csi, "agc_gain": gains.agc_gain, "fft_gain": gains.fft_gain, "rssi": gains.rssi,
            "noise_floor": noise_floor, "first_word_invalid": invalid,
            "lost": rng.random(n) < s.loss_probability, "power_dbm": power_dbm,
            "last_power_dbm": np.float64(gains.last_power_dbm),
        }

    def frame(self, sensor_id: int, position: np.ndarray, t: float, seq: int,
              rng: np.random.Generator) -> CsiFrame | None:
        """One packet for the UDP sensor servers; None when the packet is lost."""
        return self.frame_list(sensor_id, np.asarray(position, float)[None, :], [t], [seq], rng)[0]

    def frame_list(self, sensor_id: int, positions: np.ndarray, times, seqs, rng: np.random.Generator,
                   ) -> list[CsiFrame | None]:
        """Consecutive packets of one sensor as CsiFrames (None where lost), computed in one vectorised
        call. Keeps the AGC loop's memory per sensor between calls, as the chip does."""
        times = np.asarray(times, float)
        out = self.frames(sensor_id, positions, times, rng, self._last_power.get(sensor_id))
        self._last_power[sensor_id] = float(out["last_power_dbm"])
        st = self._sensor(sensor_id)
        stamps = (np.rint(times * 1e6).astype(np.int64) + st.clock_offset_us) % 2**32
        # Plain Python values in one tolist() per column, not one numpy scalar conversion per field and frame
        lost, t_list, stamp_list = out["lost"].tolist(), times.tolist(), stamps.tolist()
        rssi, floor = out["rssi"].tolist(), out["noise_floor"].tolist()
        agc, fft, invalid = out["agc_gain"].tolist(), out["fft_gain"].tolist(), out["first_word_invalid"].tolist()
        csi, raw = out["csi"], out["raw"]
        frames: list[CsiFrame | None] = []
        for i, seq in enumerate(seqs):
            if lost[i]:
                frames.append(None)
                continue
            frames.append(CsiFrame(
                sensor_id=sensor_id, seq=int(seq), host_time=t_list[i], timestamp=stamp_list[i],
                rssi=rssi[i], noise_floor=floor[i], agc_gain=agc[i], fft_gain=fft[i], channel=self.channel,
                secondary_channel=0, cwb=0, first_word_invalid=invalid[i],
                csi=csi[i], raw=raw[i], fmt=ESP_RADAR, compensated=False, mac=DRONE_MAC))
        return frames

    def _interference(self, x: np.ndarray, signal_mw: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Bursts of narrowband impulsive interference over a few consecutive packets."""
        s = self.settings
        n = len(x)
        starts = np.flatnonzero(rng.random(n) < s.burst_start_probability)
        if not len(starts):
            return x
        lengths = rng.integers(1, s.burst_max_frames + 1, size=len(starts))
        edges = np.zeros(n + s.burst_max_frames + 1, dtype=np.int32)
        np.add.at(edges, starts, 1)
        np.add.at(edges, starts + lengths, -1)
        hit = np.flatnonzero(np.cumsum(edges)[:n] > 0)
        width = rng.integers(s.burst_width[0], s.burst_width[1] + 1, size=len(hit))
        first = rng.integers(0, N_LLTF - width + 1)
        cols = np.arange(N_LLTF)
        band = (cols >= first[:, None]) & (cols < (first + width)[:, None])
        level = np.sqrt(signal_mw[hit] * 10.0 ** (rng.uniform(*s.burst_power_db, size=len(hit)) / 10.0) / 2.0)
        burst = (rng.standard_normal((len(hit), N_LLTF)) + 1j * rng.standard_normal((len(hit), N_LLTF)))
        x[hit] += (burst * band * level[:, None]).astype(np.complex64)
        return x

    def _receiver_phase(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Random common phase (CFO) and linear phase slope (timing offset) per packet; |.| = 1."""
        theta = rng.uniform(0.0, 2 * np.pi, n).astype(np.float32)
        sto = rng.uniform(-1.0, 1.0, n).astype(np.float32) * np.float32(self.settings.timing_offset_s)
        phase = theta[:, None] + np.float32(2 * np.pi * SUBCARRIER_SPACING_HZ) * sto[:, None] * _K
        out = np.empty(phase.shape, dtype=np.complex64)
        out.real = np.cos(phase)
        out.imag = np.sin(phase)
        return out


__all__ = ["CsiWorld", "WorldSettings", "DRONE_MAC"]
