"""The CSI parsing API in one place: one line (`line.py`), many lines or a file (`batch_parse.py`), the
writer back (`write.py`), and the tables and options they share. The formats: docs/csi-formats.md."""

from __future__ import annotations

from collector.csi.batch import CsiBatch
from collector.csi.batch_parse import parse_lines, parse_stream
from collector.csi.columns import ParseOptions, header
from collector.csi.line import MAX_LINE_CHARS, detect_format, parse_line, try_parse_line
from collector.csi.stats import ParseStats, Rejected
from collector.csi.write import format_line

__all__ = ["MAX_LINE_CHARS", "CsiBatch", "ParseOptions", "ParseStats", "Rejected", "detect_format", "format_line",
           "header", "parse_line", "parse_lines", "parse_stream", "try_parse_line"]
