"""One CSI frame as the rest of the system sees it, whatever line format it came in.

`csi` always holds the 52 valid LLTF subcarriers in frequency order (-26..-1, +1..+26), complex,
I + jQ from the int8 pairs (which the ESP prints imaginary first). Entries a sensor marked invalid
(`first_word_invalid`) are NaN. `raw` keeps the int8 data exactly as printed, for the recording.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

N_LLTF = 52
LLTF_SUBCARRIERS = np.r_[np.arange(-26, 0), np.arange(1, 27)]  # frequency order of `csi`

# Line formats (docs/csi-formats.md#line-formats).
ESP_RADAR = "esp-radar"  # 30 columns, with agc_gain / fft_gain; what our sensors emit
ESP_CSI = "esp-csi"  # 25 columns, classic ESP32/S2/S3/C3, no gains
ESP_CSI_C6 = "esp-csi-c6"  # 15 columns, C5/C6/C61, fft_gain before agc_gain
CSI_TOOL = "csi-tool"  # 26 columns, ESP32-CSI-Tool
FORMATS = (ESP_RADAR, ESP_CSI, ESP_CSI_C6, CSI_TOOL)


@dataclass(slots=True)
class CsiFrame:
    sensor_id: int  # assigned by the transport from the sender's address (0: unknown)
    seq: int
    host_time: float  # host receive time, seconds on the host clock
    timestamp: int  # sensor local timestamp, microseconds
    rssi: int
    noise_floor: int
    agc_gain: int | None  # 1 dB steps; None where the format has no gains
    fft_gain: int | None  # 0.25 dB steps
    channel: int
    secondary_channel: int  # 0 none, 1 above, 2 below
    cwb: int  # channel bandwidth: 0 = 20 MHz, 1 = 40 MHz
    first_word_invalid: bool
    csi: np.ndarray  # complex64 (52,)
    raw: np.ndarray  # int8, as printed
    fmt: str = ESP_RADAR
    compensated: bool = False  # the sensor already multiplied in its gain compensation
    mac: str = "00:00:00:00:00:00"
    rate: int = 11
    sig_mode: int = 0
    mcs: int = 0
    extra: dict = field(default_factory=dict)  # format-specific columns kept for the formatter

    @property
    def amplitude(self) -> np.ndarray:
        return np.abs(self.csi)
