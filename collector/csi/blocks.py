"""Cutting input into blocks for the batch parser: text at newlines (about BLOCK_BYTES each), lists of lines
(CHUNK_LINES each), and a file read block by block with bounded memory."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from itertools import islice
from typing import BinaryIO

from collector.csi.line import MAX_LINE_CHARS

CHUNK_LINES = 16384
BLOCK_BYTES = 4 << 20


def text_blocks(text: bytes) -> Iterator[bytes]:
    """Blocks of about BLOCK_BYTES, each ending with a newline."""
    pos = 0
    while pos < len(text):
        end = text.find(b"\n", pos + BLOCK_BYTES)
        end = len(text) if end < 0 else end + 1
        block = text[pos:end]
        yield block if block.endswith(b"\n") else block + b"\n"
        pos = end


def list_blocks(lines: Iterable) -> Iterator[list]:
    """Lists of CHUNK_LINES lines (the last one shorter), cut by islice rather than one append per line."""
    it = iter(lines)
    while chunk := list(islice(it, CHUNK_LINES)):
        yield chunk


def count_lines(block: list | bytes) -> int:
    return block.count(b"\n") if isinstance(block, bytes) else len(block)


def stream_blocks(f: BinaryIO, block_bytes: int = BLOCK_BYTES) -> Iterator[bytes]:
    """A file's text in blocks ending at a newline; a run of more than MAX_LINE_CHARS without a newline is
    given as one line (it is counted as oversized), so a file without newlines cannot fill the memory."""
    tail = b""
    while data := f.read(block_bytes):
        data = tail + data
        cut = data.rfind(b"\n") + 1
        if cut:
            yield data[:cut]
            tail = data[cut:]
        else:
            tail = data
        if len(tail) > max(block_bytes, 2 * MAX_LINE_CHARS):
            yield tail[: MAX_LINE_CHARS + 1] + b"\n"  # one oversized line stands for the lot
            tail = b""
    if tail:
        yield tail + b"\n"
