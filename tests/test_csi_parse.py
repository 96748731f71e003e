"""CSI line parser: real fixtures, hand-checked values, round trips across formats, bad input never crashes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from _paths import CSI_FIXTURES
from hypothesis import given, settings
from hypothesis import strategies as st

from collector.csi import layout
from collector.csi.columns import COLUMNS, STRING_COLUMNS
from collector.csi.frame import CSI_TOOL, ESP_CSI, ESP_CSI_C6, ESP_RADAR, FORMATS, CsiFrame
from collector.csi.limits import field_range
from collector.csi.line import parse_one
from collector.csi.parse import (
    MAX_LINE_CHARS,
    ParseOptions,
    detect_format,
    format_line,
    header,
    parse_line,
    parse_lines,
    try_parse_line,
)
from collector.csi.radar_fast import parse_radar
from collector.csi.write import _format_general

FIXTURES = CSI_FIXTURES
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


# --------------------------------------------------------------------------------------------- esp-radar fast paths

RADAR_INTS = [c for c in COLUMNS[ESP_RADAR] if c not in STRING_COLUMNS]


def _same_frame(a: CsiFrame, b: CsiFrame) -> None:
    """Field by field, types included (a Python int must not become a numpy scalar)."""
    for f in dataclasses.fields(CsiFrame):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert type(x) is type(y) and x == y, (f.name, x, y)
    for k in a.extra:
        assert type(a.extra[k]) is type(b.extra[k]), k
    assert list(a.extra) == list(b.extra)


@st.composite
def radar_lines(draw: st.DrawFn, bad_column: str | None = None) -> str:
    """A valid esp-radar line: every integer column random within what the chip prints, 104 to 130 int8 values;
    `bad_column`: that column just outside its range or far beyond int64."""
    cols = {c: draw(st.integers(*field_range(c, ESP_RADAR))) for c in RADAR_INTS}
    if bad_column is not None:
        lo, hi = field_range(bad_column, ESP_RADAR)
        cols[bad_column] = draw(st.sampled_from([lo - 1, hi + 1, 10**20, -(10**20), hi + 40000]))
    values = draw(st.lists(st.integers(-128, 127), min_size=104, max_size=130))
    cols |= {"type": "CSI_DATA", "taget": draw(st.sampled_from(["unknown", "x y"])), "mac": "1a:00:00:00:00:01"}
    sep = draw(st.sampled_from([", ", ","]))
    return ",".join(str(cols[c]) for c in COLUMNS[ESP_RADAR]) + ',"[' + sep.join(map(str, values)) + ']"'


@st.composite
def mutated(draw: st.DrawFn, line: str) -> str:
    chars = st.sampled_from(list("0123456789-+, _[]\"\t\nx") + ["\x1c", "\u0663", "é"])
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(line)))
        op = draw(st.sampled_from(["insert", "delete", "replace", "cut", "pad"]))
        if op == "insert":
            line = line[:i] + draw(chars) + line[i:]
        elif op == "delete":
            line = line[:i] + line[i + 1:]
        elif op == "replace":
            line = line[:i] + draw(chars) + line[i + 1:]
        elif op == "cut":
            line = line[:i]
        else:
            line = draw(st.sampled_from([" ", "\n", "\r\n", "\x1c"])) + line + draw(st.sampled_from(["", "\n", " "]))
    return line


@settings(max_examples=300, deadline=None)
@given(radar_lines(), st.booleans(), st.booleans())
def test_radar_fast_path_matches_general_path(line: str, reversed_order: bool, as_bytes: bool) -> None:
    opts = ParseOptions(reversed_radar=reversed_order)
    general = parse_one(line, None, 3, 1.25, opts)
    fast = parse_radar(line.encode() if as_bytes else line, MAX_LINE_CHARS, 3, 1.25, opts)
    assert isinstance(general, CsiFrame)
    _same_frame(fast, general)
    _same_frame(parse_line(line, sensor_id=3, host_time=1.25, options=opts), general)


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(RADAR_INTS).flatmap(lambda c: st.tuples(st.just(c), radar_lines(c))))
def test_out_of_range_header_value_drops_the_line_naming_field_and_value(case: tuple[str, str]) -> None:
    column, line = case
    value = int(line.split(",")[COLUMNS[ESP_RADAR].index(column)])
    assert parse_radar(line, MAX_LINE_CHARS, 0, 0.0, ParseOptions()) is None  # saturated or not: not its call
    result = try_parse_line(line)
    assert result == "out_of_range" and (result.field, result.value) == (column, value)
    assert parse_line(line) is None
    batch, stats = parse_lines([line, line.replace(f",{value},", ",0,", 1) if column == "rssi" else line])
    assert stats.out_of_range >= 1 and stats.out_of_range_fields[column] >= 1
    assert f"line 1: {column} = {value}" in stats.first_problem


@settings(max_examples=400, deadline=None)
@given(radar_lines().flatmap(mutated))
def test_radar_fast_path_on_mutated_lines(line: str) -> None:
    """Both reject, or both give the same frame; a rejection keeps the general path's reason."""
    opts = ParseOptions()
    general = parse_one(line, None, 0, 0.0, opts)
    for given_line in (line, line.encode("utf-8", "surrogatepass")):
        fast = parse_radar(given_line, MAX_LINE_CHARS, 0, 0.0, opts)
        if fast is not None:
            assert isinstance(general, CsiFrame), (line, general)
            _same_frame(fast, general)
        result = try_parse_line(given_line)
        if isinstance(general, str):
            assert result == general
        else:
            _same_frame(result, general)


def test_radar_fast_path_edge_cases() -> None:
    good = format_line(_frame(), ESP_RADAR)
    assert parse_radar(good, MAX_LINE_CHARS, 0, 0.0, ParseOptions()) is not None
    # np.fromstring reads these where int() does not, or int() reads them and fromstring does not: the fast
    # path leaves them all to the general path
    for bad, expected in (("-", "garbage"), (" ", "garbage"), ("- 5", "garbage"), ("1 2", "garbage"), ("1_0", 10),
                          ("+5", 5)):
        line = good.replace('"[', f'"[{bad}, ', 1)
        assert parse_radar(line, MAX_LINE_CHARS, 0, 0.0, ParseOptions()) is None
        result = try_parse_line(line)
        assert result == expected if isinstance(expected, str) else result.raw[0] == expected
    assert parse_radar(good.replace('"[', '"[ 007 , ', 1), MAX_LINE_CHARS, 0, 0.0, ParseOptions()).raw[0] == 7
    assert try_parse_line(good.replace(",-57,", ",99999999999999999999,")) == "out_of_range"
    assert try_parse_line(good + "\r\n").seq == 7 and try_parse_line(good.encode() + b"\n").seq == 7
    assert try_parse_line(memoryview(good.encode())).seq == 7 and try_parse_line(bytearray(good.encode())).seq == 7


@settings(max_examples=200, deadline=None)
@given(radar_lines(), st.integers(0, 2**32 - 1),
       st.sampled_from([{}, {"len": 128}, {"log_timestamp": 5, "taget": "t"}]))
def test_radar_writer_fast_path_matches_general(line: str, seq: int, extra: dict) -> None:
    frame = parse_line(line)
    if frame is None:
        return  # a huge header value no CsiFrame of ours carries: not the writer's case
    frame.extra = dict(frame.extra, **extra) if extra else {}
    general = _format_general(frame, ESP_RADAR, ParseOptions(), seq)
    assert format_line(frame, ESP_RADAR, seq=seq) == general
    assert format_line(frame, ESP_RADAR) == _format_general(frame, ESP_RADAR, ParseOptions(), None)
    back = parse_line(general)
    assert back.seq == seq and np.array_equal(back.raw, frame.raw)
