"""The column tables of the four ESP CSI line formats (docs/csi-formats.md#line-formats) and the options both the
parser (`parse.py`) and the writer (`write.py`) take. Tables only, no parsing."""

from __future__ import annotations

from dataclasses import dataclass

from collector.csi.frame import CSI_TOOL, ESP_CSI, ESP_CSI_C6, ESP_RADAR, FORMATS

# Canonical column names (CsiFrame field names where a column maps onto one), data column excluded.
COLUMNS: dict[str, tuple[str, ...]] = {
    ESP_RADAR: (
        "type seq log_timestamp taget_seq taget mac rssi rate sig_mode mcs cwb smoothing not_sounding aggregation "
        "stbc fec_coding sgi noise_floor ampdu_cnt channel secondary_channel timestamp ant sig_len rx_state "
        "agc_gain fft_gain len first_word_invalid"
    ).split(),
    ESP_CSI: (
        "type seq mac rssi rate sig_mode mcs cwb smoothing not_sounding aggregation stbc fec_coding sgi noise_floor "
        "ampdu_cnt channel secondary_channel timestamp ant sig_len rx_state len first_word_invalid"
    ).split(),
    ESP_CSI_C6: (
        "type seq mac rssi rate noise_floor fft_gain agc_gain channel timestamp sig_len rx_state len first_word_invalid"
    ).split(),
    CSI_TOOL: (
        "type role mac rssi rate sig_mode mcs cwb smoothing not_sounding aggregation stbc fec_coding sgi noise_floor "
        "ampdu_cnt channel secondary_channel timestamp ant sig_len rx_state real_time_set real_timestamp len"
    ).split(),
}
HEADERS: dict[str, str] = {
    ESP_RADAR: "type,seq,timestamp,taget_seq,taget,mac,rssi,rate,sig_mode,mcs,cwb,smoothing,not_sounding,aggregation,"
    "stbc,fec_coding,sgi,noise_floor,ampdu_cnt,channel_primary,channel_secondary,local_timestamp,ant,sig_len,"
    "rx_state,agc_gain,fft_gain,len,first_word_invalid,data",
    ESP_CSI: "type,id,mac,rssi,rate,sig_mode,mcs,bandwidth,smoothing,not_sounding,aggregation,stbc,fec_coding,sgi,"
    "noise_floor,ampdu_cnt,channel,secondary_channel,local_timestamp,ant,sig_len,rx_state,len,first_word,data",
    ESP_CSI_C6: "type,seq,mac,rssi,rate,noise_floor,fft_gain,agc_gain,channel,local_timestamp,sig_len,rx_state,len,"
    "first_word,data",
    CSI_TOOL: "type,role,mac,rssi,rate,sig_mode,mcs,bandwidth,smoothing,not_sounding,aggregation,stbc,fec_coding,sgi,"
    "noise_floor,ampdu_cnt,channel,secondary_channel,local_timestamp,ant,sig_len,rx_state,real_time_set,"
    "real_timestamp,len,CSI_DATA",
}
# The chip's own names for the esp-radar columns, as esp-radar's console_test prints its header (Espressif's desktop
# tool writes HEADERS[ESP_RADAR] instead). Same columns, same order: a header only names a format.
CONSOLE_TEST_HEADER = ("type,sequence,timestamp,taget_seq,taget,mac,rssi,rate,sig_mode,mcs,bandwidth,smoothing,"
                       "not_sounding,aggregation,stbc,fec_coding,sgi,noise_floor,ampdu_cnt,channel,secondary_channel,"
                       "local_timestamp,ant,sig_len,rx_state,agc_gain,fft_gain,len,first_word,data")
KNOWN_HEADERS: dict[str, str] = {h: f for f, h in HEADERS.items()} | {CONSOLE_TEST_HEADER: ESP_RADAR}
# Espressif's desktop tool replaces esp-radar's log timestamp by the host's wall clock as text
# ("2025-08-26 09:30:16.322"): that column then gives the frame's host time.
WALL_CLOCK_COLUMN = "log_timestamp"
STRING_COLUMNS = {"type", "taget", "mac", "role"}
FLOAT_COLUMNS = {"real_timestamp"}
INT_FIELDS = (
    "seq", "timestamp", "rssi", "noise_floor", "channel", "secondary_channel", "cwb", "rate", "sig_mode", "mcs",
)
# Columns that land in CsiFrame fields; every other column is kept in `CsiFrame.extra`.
FRAME_COLUMNS = set(INT_FIELDS) | {"agc_gain", "fft_gain", "first_word_invalid", "mac", "type"}
DEFAULTS = {"seq": -1, "secondary_channel": 0, "cwb": 0, "rate": 11, "sig_mode": 0, "mcs": 0}


@dataclass
class ParseOptions:
    reversed_radar: bool = False  # esp-radar data in the older order (+1..+26 first)
    csi_tool_first_word_invalid: bool = True  # ESP32-CSI-Tool prints no flag; classic ESP32 always has it
    compensated: bool = False  # the sensor already multiplied in its gain compensation


def check_format(fmt: str) -> None:
    if fmt not in FORMATS:
        raise ValueError(f"unknown CSI format {fmt!r}; expected one of {FORMATS}")


def header(fmt: str) -> str:
    """The header line of `fmt` (the column names as the firmware prints them)."""
    check_format(fmt)
    return HEADERS[fmt]
