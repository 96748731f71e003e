"""Every line variant real ESP tools print parses, one line at a time and in batches, to the same frames.

Fixtures under tests/fixtures/csi/ are written by hand after Espressif's esp-radar `console_test` and its
desktop tool (docs/csi-formats.md): the chip's own header names, `[v,v,...]` data, base64 data, CRLF, text
glued before CSI_DATA, a line cut off by a reboot, and the desktop tool's wall-clock timestamps.
"""

from __future__ import annotations

import base64
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from collector.csi.columns import CONSOLE_TEST_HEADER, HEADERS
from collector.csi.frame import ESP_RADAR
from collector.csi.parse import detect_format, parse_line, parse_lines, try_parse_line

HERE = Path(__file__).resolve().parent / "fixtures" / "csi"
DECIMAL, BASE64, DESKTOP = HERE / "console_test_decimal.log", HERE / "console_test_base64.log", \
    HERE / "esp_csi_tool_desktop.csv"


def _data_values(line: str) -> list[int]:
    return [int(v) for v in line[line.index('"[') + 2: line.rindex(']"')].split(",")]


def _same_as_one_line(lines: list[str], batch) -> None:
    """The batch holds exactly the frames the one-line parser gives, in order."""
    one = [f for f in map(parse_line, lines) if f is not None]
    assert len(one) == len(batch)
    for i, f in enumerate(one):
        np.testing.assert_array_equal(batch.raw[i, : batch.raw_len[i]], f.raw)
        np.testing.assert_array_equal(batch.csi[i], f.csi)
        assert (batch.seq[i], batch.rssi[i], batch.agc_gain[i], batch.fft_gain[i]) == (f.seq, f.rssi, f.agc_gain,
                                                                                      f.fft_gain)
        assert batch.host_time[i] == f.host_time


def test_chip_header_names_the_esp_radar_format() -> None:
    assert detect_format(CONSOLE_TEST_HEADER) == ESP_RADAR == detect_format(HEADERS[ESP_RADAR])
    assert try_parse_line(CONSOLE_TEST_HEADER) == "not_csi"


@pytest.mark.parametrize("as_bytes", [False, True])
def test_console_test_log_boot_text_glued_text_reboot_cut_and_crlf(as_bytes: bool) -> None:
    raw = DECIMAL.read_bytes()
    assert b"\r\n" in raw
    batch, stats = parse_lines(raw if as_bytes else raw.decode())
    assert stats.parsed == len(batch) == 9 and list(batch.seq) == [0, 1, 2, 3, 4, 5, 6, 8, 9]
    assert stats.headers == 1 and stats.glued == 1 and stats.truncated == 1  # seq 7 was cut by the reboot
    assert stats.garbage == stats.out_of_range == 0
    lines = raw.decode().split("\r\n")
    first = next(line for line in lines if line.startswith("CSI_DATA"))
    np.testing.assert_array_equal(batch.raw[0, :104], _data_values(first))  # "[v,v,...]" without spaces
    assert batch.agc_gain[0] == 55 and batch.fft_gain[0] == -50 and batch.extra["taget"][0] == "point_3"
    assert batch.extra["taget_seq"][0] == 3 and batch.timestamp[0] == 6_389_017 and batch.channel[0] == 11
    _same_as_one_line(lines, batch)
    glued = next(line for line in lines if "csi> CSI_DATA" in line)
    assert parse_line(glued).seq == 6 and parse_line(glued + "\r\n").seq == 6
    assert try_parse_line(next(line for line in lines if "ets Jun" in line)) == "truncated"


def test_spaced_and_unspaced_data_lists_give_the_same_frame() -> None:
    line = next(x for x in DECIMAL.read_text().splitlines() if x.startswith("CSI_DATA"))
    spaced = line.replace(",", ", ").replace(", ", ",", 29)  # only inside the brackets
    assert spaced != line and spaced.split('"[')[0] == line.split('"[')[0]
    a, b = parse_line(line), parse_line(spaced)
    np.testing.assert_array_equal(a.raw, b.raw)
    batch, stats = parse_lines([line, spaced])
    assert stats.parsed == 2 and np.array_equal(batch.raw[0], batch.raw[1])


def test_base64_data() -> None:
    lines = BASE64.read_text().splitlines()
    batch, stats = parse_lines(lines)
    assert stats.parsed == len(batch) == 5 and stats.not_csi == 2
    for i, line in enumerate(lines[2:]):
        want = np.frombuffer(base64.b64decode(line.rsplit(",", 1)[1]), np.int8)  # decoded by hand
        np.testing.assert_array_equal(batch.raw[i, : batch.raw_len[i]], want)
        frame = parse_line(line)
        np.testing.assert_array_equal(frame.raw, want)
        assert frame.csi[0] == complex(want[1], want[0])  # (imaginary, real) pairs, -26 first
    _same_as_one_line(lines, batch)
    assert try_parse_line(lines[2][:-8]) == "truncated"  # cut inside the base64 text
    assert try_parse_line(lines[2][:-4] + "!!!!") == "truncated"


def test_desktop_tool_wall_clock_is_the_host_time() -> None:
    lines = DESKTOP.read_text().splitlines()
    batch, stats = parse_lines(lines)
    assert stats.parsed == 5 and stats.headers == 1 and stats.garbage == 0
    t0 = datetime(2025, 8, 26, 9, 30, 16, 322000, tzinfo=UTC).timestamp()
    np.testing.assert_allclose(batch.host_time, t0 + 0.020 * np.arange(5), atol=1e-6)
    assert batch.wall_clock.all() and "log_timestamp" not in batch.extra
    np.testing.assert_array_equal(batch.raw[0, :104], _data_values(lines[1]))  # "[v, v, ...]" with spaces
    _same_as_one_line(lines, batch)
    frame = parse_line(lines[1])
    assert frame.host_time == pytest.approx(t0) and frame.extra["taget"] == "unknown"
    assert parse_line(lines[1], host_time=7.5).host_time == 7.5  # a caller's own receive time wins
    # a log timestamp that is neither an integer nor the wall-clock text is garbage
    assert try_parse_line(lines[1].replace("2025-08-26 09:30:16.322", "yesterday")) == "garbage"
    mixed, st = parse_lines(lines[1:] + [next(x for x in DECIMAL.read_text().splitlines() if x.startswith("CSI"))])
    assert st.parsed == 6 and list(mixed.wall_clock) == [True] * 5 + [False]
