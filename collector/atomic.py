"""Atomic file replacement: a crash, Ctrl-C or kill -9 leaves the old file or the new one, never half of one.

The new content goes to a hidden temporary file in the same folder (same file system, so the rename is
atomic), is fsynced, renamed over the target, and the folder is fsynced so the rename itself survives a
power cut. On any error or interrupt the temporary file is removed; only a kill -9 (or a power cut) can
leave one behind, named `.<name>.<pid>-<random>.tmp`, which `leftover_temp_files` finds.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

TMP_SUFFIX = ".tmp"


def fsync_dir(path: Path) -> None:
    """Make a rename inside `path` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> Path:
    """Call `write(handle)` on a temporary file, then replace `path` with it; returns `path`.

    Raises what `write` or the file system raised (OSError for a full disk...), with `path` untouched.
    The temporary name is unique per call, so two processes writing the same file do not mix bytes.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}{TMP_SUFFIX}")
    try:
        with open(tmp, "xb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass  # nothing more to do; leftover_temp_files finds it later
        raise
    return path


def leftover_temp_files(folder: Path) -> list[Path]:
    """Temporary files an interrupted `atomic_write` left in `folder` (not recursive)."""
    return sorted(Path(folder).glob(f".*{TMP_SUFFIX}"))
