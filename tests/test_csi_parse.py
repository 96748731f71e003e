"""CSI line parser: real fixtures, hand-checked values, round trips across formats, bad input never crashes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from collector.csi import layout
from collector.csi.frame import CSI_TOOL, ESP_CSI, ESP_CSI_C6, ESP_RADAR, FORMATS, CsiFrame
from collector.csi.parse import ParseOptions, detect_format, format_line, header, parse_line, parse_lines

FIXTURES = Path("/work/shared/fixtures/csi")
HT40 = FIXTURES / "esp-csi_classic_ht40.csv"
TOOL = FIXTURES / "esp32-csi-tool_example.csv"


def _frame(seq: int = 7, secondary: int = 0, fwi: bool = False, seed: int = 0) -> CsiFrame:
    rng = np.random.default_rng(seed)
    csi = (rng.integers(-40, 40, 52) + 1j * rng.integers(-40, 40, 52)).astype(np.complex64)
    return CsiFrame(
        sensor_id=1, seq=seq, host_time=1.5, timestamp=123456, rssi=-57, noise_floor=-96, agc_gain=57, fft_gain=-55,
        channel=11, secondary_channel=secondary, cwb=0, first_word_invalid=fwi, csi=csi, raw=np.zeros(0, np.int8),
        fmt="synthetic",
    )


@pytest.mark.parametrize(("path", "fmt", "rows"), [(HT40, ESP_CSI, 167), (TOOL, CSI_TOOL, 60)])
def test_fixture_every_row_parsed(path: Path, fmt: str, rows: int) -> None:
    text = path.read_text()
    assert detect_format(text.splitlines()[0]) == fmt  # the header names the format
    assert detect_format(text.splitlines()[1]) == fmt  # and so does a data line
    batch, stats = parse_lines(text)
    assert (stats.parsed, stats.headers, stats.garbage, stats.truncated) == (rows, 1, 0, 0)
    assert len(batch) == rows and set(batch.fmt) == {fmt}
    # the fast columnar path and the one-line path agree on every row
    for i, line in enumerate(text.splitlines()[1:]):
        one = parse_line(line)
        np.testing.assert_array_equal(batch.csi[i], one.csi)
        assert batch[i].seq == one.seq and batch[i].rssi == one.rssi and batch[i].mac == one.mac


def test_ht40_values_by_hand() -> None:
    line = HT40.read_text().splitlines()[1]
    frame = parse_line(line)
    values = [int(v) for v in line.split('"[')[1].rstrip(']"').split(",")]
    assert frame.seq == 2534 and frame.rssi == -57 and frame.secondary_channel == 2 and frame.first_word_invalid
    assert frame.agc_gain is None and frame.raw.size == 384
    # secondary below: LLTF -26 starts at byte 12 (imag -5, real -19); +1 at byte 66; +26 at bytes 116, 117
    assert frame.csi[0] == complex(values[13], values[12]) == complex(-19, -5)
    assert frame.csi[26] == complex(values[67], values[66])
    assert frame.csi[51] == complex(values[117], values[116])
    assert not np.isnan(frame.csi).any()  # the invalid first word lies outside the LLTF here


def test_csi_tool_values_by_hand() -> None:
    frame = parse_line(TOOL.read_text().splitlines()[1])
    # "[18 38 97 0 -20 -1 ...": secondary none, +1 is entry 1 = bytes 2,3 (the invalid first word), +2 = bytes 4,5
    assert np.isnan(frame.csi[26])
    assert frame.csi[27] == complex(-1, -20)
    assert frame.csi[0] == complex(-20, 8)  # -26 = entry 38 = bytes 76, 77 ("8 -20")
    kept = parse_line(TOOL.read_text().splitlines()[1], options=ParseOptions(csi_tool_first_word_invalid=False))
    assert kept.csi[26] == complex(0, 97)


def test_layout_table() -> None:
    np.testing.assert_array_equal(layout.lltf_entries(0)[:3], [38, 39, 40])
    np.testing.assert_array_equal(layout.lltf_entries(0)[26:28], [1, 2])
    assert layout.find_layout(2, 384).mode == "HT40" and layout.find_layout(0, 999) is None
    raw = np.arange(128).astype(np.int8)
    csi = layout.pick_lltf(raw, 0, 128)
    assert csi[0] == complex(77, 76) and csi[26] == complex(3, 2)
    with pytest.raises(ValueError, match="secondary_channel"):
        layout.lltf_entries(5)


@pytest.mark.parametrize("secondary", [0, 2])
def test_round_trip_all_formats(secondary: int) -> None:
    frame = _frame(secondary=secondary)
    for fmt in FORMATS:
        line = format_line(frame, fmt)
        assert detect_format(line) == fmt and detect_format(header(fmt)) == fmt
        back = parse_line(line)
        assert back.fmt == fmt and back.rssi == -57 and back.channel == 11
        finite = ~np.isnan(back.csi)
        np.testing.assert_allclose(back.amplitude[finite], frame.amplitude[finite])
        if fmt == CSI_TOOL and secondary == 0:  # no flag in that format: +1 assumed invalid
            assert np.flatnonzero(~finite).tolist() == [26]
        else:
            assert finite.all()
        again = parse_line(format_line(back, fmt))  # same format: the printed data survive exactly
        np.testing.assert_array_equal(again.raw, back.raw)
    assert parse_line(format_line(frame, ESP_RADAR)).agc_gain == 57
    assert parse_line(format_line(frame, ESP_CSI_C6)).fft_gain == -55


def test_chained_conversion_keeps_amplitudes() -> None:
    frame = _frame(fwi=True)
    current = frame
    for fmt in (ESP_RADAR, ESP_CSI, ESP_CSI_C6, CSI_TOOL, ESP_RADAR):
        current = parse_line(format_line(current, fmt))
    finite = ~np.isnan(current.csi)
    np.testing.assert_allclose(current.amplitude[finite], frame.amplitude[finite])


def test_reversed_radar_order() -> None:
    frame = _frame()
    opts = ParseOptions(reversed_radar=True)
    line = format_line(frame, ESP_RADAR, opts)
    np.testing.assert_array_equal(parse_line(line, options=opts).csi, frame.csi)
    assert not np.array_equal(parse_line(line).csi, frame.csi)


def test_bad_lines_counted_and_skipped() -> None:
    good = format_line(_frame(), ESP_RADAR)
    lines = [
        header(ESP_RADAR), good, "I (1234) wifi: connected", good[: len(good) // 2], good.replace(",-57,", ",x,"),
        good + "9" * 9000, b"CSI_DATA,\xff\xfe", good.encode(), "", good.replace("CSI_DATA,7,", "CSI_DATA,"),
        good.replace('"[', '"[300, '),
    ]
    batch, stats = parse_lines(lines)
    assert stats.parsed == 2 and len(batch) == 2
    assert (stats.not_csi, stats.headers, stats.truncated, stats.oversized, stats.non_utf8) == (3, 1, 1, 1, 1)
    assert stats.garbage == 3
    assert parse_line(lines[3]) is None and parse_line(lines[6]) is None


def test_mixed_formats_keep_input_order() -> None:
    frames = [_frame(seq=k, seed=k) for k in range(8)]
    lines = [format_line(f, FORMATS[k % 4]) for k, f in enumerate(frames)]
    batch, stats = parse_lines(lines + ["noise"])
    assert stats.parsed == 8 and list(batch.fmt) == [FORMATS[k % 4] for k in range(8)]
    np.testing.assert_array_equal(batch.seq[[0, 1, 2]], [0, 1, 2])  # csi-tool has no sequence number
    assert batch.seq[3] == -1
    for k, f in enumerate(batch.frames()):
        finite = ~np.isnan(f.csi)
        np.testing.assert_allclose(f.amplitude[finite], frames[k].amplitude[finite])


@settings(max_examples=150, deadline=None)
@given(st.lists(st.one_of(st.text(max_size=300), st.binary(max_size=300),
                          st.builds(lambda cut: format_line(_frame(), ESP_CSI)[:cut], st.integers(0, 700))),
                max_size=12))
def test_fuzz_never_crashes(lines: list) -> None:
    batch, stats = parse_lines(lines)
    assert stats.parsed == len(batch) and stats.parsed + stats.skipped == len(lines)
    for line in lines:
        parse_line(line)
