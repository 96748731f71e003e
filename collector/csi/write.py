"""CsiFrame -> one CSI line of any of the four formats (the inverse of `parse.parse_line`).

Same format as the frame came in: the raw data are printed exactly. Another format: the data are rebuilt from
`csi` (formats 2-4 get a full raw buffer with the LLTF at its offsets).

The simulated sensors print one esp-radar line per frame (~900k per simulated mission), so an esp-radar frame
that is printed as esp-radar takes `_format_radar`: one %-template for the 29 header columns and a table of
the 256 int8 texts for the data. It prints exactly what the general path prints (a test checks both).
"""

from __future__ import annotations

import numpy as np

from collector.csi import layout
from collector.csi.columns import COLUMNS, FRAME_COLUMNS, ParseOptions, check_format
from collector.csi.frame import CSI_TOOL, ESP_CSI_C6, ESP_RADAR, N_LLTF, CsiFrame

# The esp-radar columns a frame may carry in `extra` ("len" is printed from the data length unless given).
_RADAR_EXTRA = frozenset(c for c in COLUMNS[ESP_RADAR] if c not in FRAME_COLUMNS)
_RADAR_TEMPLATE = "CSI_DATA," + ",".join(["%s"] * 28) + ',"['
_INT8_TEXT = np.array([str(v) for v in np.arange(256, dtype=np.uint8).view(np.int8).tolist()], dtype=object)


def _printed_values(frame: CsiFrame, fmt: str, opts: ParseOptions) -> tuple[np.ndarray, int]:
    """(int8 data to print, `len` column). Same format: the raw data as printed; else rebuilt from `csi`."""
    if frame.fmt == fmt and frame.raw.size:
        return frame.raw.astype(np.int8), int(frame.extra.get("len", frame.raw.size))
    csi = np.nan_to_num(frame.csi.astype(np.complex128), nan=0.0)
    real = np.clip(np.round(csi.real), -128, 127).astype(np.int8)
    imag = np.clip(np.round(csi.imag), -128, 127).astype(np.int8)
    if fmt == ESP_RADAR:
        values = np.zeros(2 * N_LLTF, np.int8)
        entries = layout.filtered_order(opts.reversed_radar)
    else:
        chip = layout.ESP32C6 if fmt == ESP_CSI_C6 else layout.ESP32
        values = np.zeros(layout.SHORTEST_BUFFER_BYTES[chip], np.int8)
        entries = layout.lltf_entries(frame.secondary_channel if chip == layout.ESP32 else 0, chip)
    values[2 * entries], values[2 * entries + 1] = imag, real
    return values, values.size


def _format_radar(frame: CsiFrame, seq: int) -> str:
    """esp-radar line of an esp-radar frame whose `extra` holds only esp-radar columns."""
    ex = frame.extra
    get = ex.get
    raw = frame.raw.astype(np.int8, copy=False)
    head = _RADAR_TEMPLATE % (
        seq, get("log_timestamp", frame.timestamp // 1000), get("taget_seq", 0), get("taget", "unknown"), frame.mac,
        frame.rssi, frame.rate, frame.sig_mode, frame.mcs, frame.cwb, get("smoothing", 0), get("not_sounding", 0),
        get("aggregation", 0), get("stbc", 0), get("fec_coding", 0), get("sgi", 0), frame.noise_floor,
        get("ampdu_cnt", 0), frame.channel, frame.secondary_channel, frame.timestamp, get("ant", 0),
        get("sig_len", 0), get("rx_state", 0), frame.agc_gain or 0, frame.fft_gain or 0,
        int(ex["len"]) if "len" in ex else raw.size, int(frame.first_word_invalid),
    )
    return head + ", ".join(_INT8_TEXT[raw.view(np.uint8)].tolist()) + ']"'


def format_line(frame: CsiFrame, fmt: str, options: ParseOptions | None = None, seq: int | None = None) -> str:
    """One line of `fmt` (no newline). `seq`: print this sequence number instead of `frame.seq`."""
    check_format(fmt)
    if seq is None and frame.seq < 0:
        seq = 0  # no sequence number (an ESP32-CSI-Tool frame): a chip never prints a negative one
    if fmt == ESP_RADAR and frame.fmt == ESP_RADAR and frame.raw.size and frame.extra.keys() <= _RADAR_EXTRA:
        return _format_radar(frame, frame.seq if seq is None else seq)
    return _format_general(frame, fmt, options or ParseOptions(), seq)


def _format_general(frame: CsiFrame, fmt: str, opts: ParseOptions, seq: int | None) -> str:
    values, length = _printed_values(frame, fmt, opts)
    fwi = frame.first_word_invalid
    if not (frame.fmt == fmt and frame.raw.size):  # rebuilt: flag only what is really missing where it lands
        chip = layout.ESP32C6 if fmt == ESP_CSI_C6 else layout.ESP32
        mask = layout.first_word_mask(frame.secondary_channel if chip == layout.ESP32 else 0, chip)
        fwi = fwi and bool(np.isnan(frame.csi[mask]).any())
    special = {
        "type": "CSI_DATA", "len": length, "first_word_invalid": int(fwi),
        "agc_gain": frame.agc_gain or 0, "fft_gain": frame.fft_gain or 0, "mac": frame.mac,
        "log_timestamp": frame.timestamp // 1000, "taget": "unknown", "role": "PASSIVE",
        "real_timestamp": f"{frame.host_time:.6f}",
    }
    if seq is not None:
        special["seq"] = seq
    fields = []
    for name in COLUMNS[fmt]:
        if name in frame.extra and name not in ("len", "type"):
            fields.append(str(frame.extra[name]))
        elif name in special:
            fields.append(str(special[name]))
        else:
            fields.append(str(getattr(frame, name, 0)))
    if fmt == CSI_TOOL:
        data = "[" + " ".join(map(str, values.tolist())) + " ]"
    else:
        data = '"[' + (", " if fmt == ESP_RADAR else ",").join(map(str, values.tolist())) + ']"'
    return ",".join(fields) + "," + data
