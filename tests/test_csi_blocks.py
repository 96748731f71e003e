"""The columnar parser on a list of lines spanning two blocks: the same frames as the one-line parser, the
signs and int8 ends read right (first block, read whole), a misplaced '-' drops just its line (second block,
sorted line by line), and the CSI joined across the blocks."""

from __future__ import annotations

import numpy as np
from _paths import CSI_FIXTURES

from collector.csi.blocks import CHUNK_LINES
from collector.csi.parse import parse_line, parse_lines, try_parse_line

TOOL = CSI_FIXTURES / "esp32-csi-tool_example.csv"


def test_list_across_blocks_matches_one_line_parser() -> None:
    rows = TOOL.read_text().splitlines()[1:]
    first = rows[0]
    assert first.count("[18 38 97 ") == 1
    edited = [first.replace("[18 38 97 ", f"[18 {tok} 97 ") for tok in ("-128", "127", "0", "-1")]
    bad = [first.replace("[18 38 97 ", f"[18 {tok} 97 ") for tok in ("1-2", "5-", "--5", "-", "128", "-129")]
    good = rows + edited
    lines = (good * (CHUNK_LINES // len(good) + 2))[: CHUNK_LINES + 100]
    at = [CHUNK_LINES + k for k in (3, 50, 51, 60, 70, 99)]  # the first block all good: read whole, columnar
    for k, b in zip(at, bad, strict=True):
        lines[k] = b
    batch, stats = parse_lines(lines)
    assert all(isinstance(try_parse_line(b), str) for b in bad)
    assert stats.parsed == len(batch) == len(lines) - len(bad) and stats.garbage == len(bad)
    kept = [line for k, line in enumerate(lines) if k not in at]
    singles = {line: parse_line(line) for line in set(kept)}
    assert {int(singles[e].raw[1]) for e in edited} == {-128, 127, 0, -1}
    for i, line in enumerate(kept):
        one = singles[line]
        np.testing.assert_array_equal(batch.raw[i, : batch.raw_len[i]], one.raw)
        np.testing.assert_array_equal(batch.csi[i], one.csi)  # NaN where the first word is invalid, both
        assert batch[i].timestamp == one.timestamp and batch[i].extra == one.extra
