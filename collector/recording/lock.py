"""One writer per run folder: `run.lock` holds the writer's pid and host, and an OS lock on it.

Two `collect --resume` of one run would both fly every point and one resume record would be lost. The lock
is `fcntl.flock` on `run.lock`: the OS releases it when the process dies, however it dies (kill -9 too), so a
lock file left behind by a dead writer is stale by construction and is simply taken over; its pid is only
there to name the holder in the error. Where `fcntl` is missing (Windows) the pid alone decides: a pid that
no longer runs on this host is a stale lock. Within one process a folder may be opened again (tests, an
importer followed by a reader): the lock is per process, counted.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

from collector.recording.meta import RecordingError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

LOCK_NAME = "run.lock"
_held: dict[Path, list] = {}  # resolved run folder -> [fd or None, count], this process


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # exists, another user's
    return True


def _holder(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def acquire(run_dir: Path) -> None:
    """Lock `run_dir` for this process, or RecordingError naming the process that holds it."""
    key = Path(run_dir).resolve()
    if key in _held:
        _held[key][1] += 1
        return
    path = key / LOCK_NAME
    mine = json.dumps({"pid": os.getpid(), "host": socket.gethostname()})
    if fcntl is not None:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise RecordingError(path, "", f"cannot create the run lock: {e.strerror or e}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            h = _holder(path)
            raise RecordingError(path, "", f"run is in use by another collect (pid {h.get('pid', '?')} on "
                                           f"{h.get('host', '?')}); wait for it to end") from None
        os.ftruncate(fd, 0)
        os.write(fd, mine.encode())
        _held[key] = [fd, 1]
        return
    h = _holder(path)  # pragma: no cover - without flock: the pid decides
    if path.exists() and h.get("host") == socket.gethostname() and isinstance(h.get("pid"), int) \
            and h["pid"] != os.getpid() and _alive(h["pid"]):
        raise RecordingError(path, "", f"run is in use by another collect (pid {h['pid']}); wait for it to end")
    path.write_text(mine, encoding="utf-8")
    _held[key] = [None, 1]


def release(run_dir: Path) -> None:
    key = Path(run_dir).resolve()
    entry = _held.get(key)
    if entry is None:
        return
    entry[1] -= 1
    if entry[1] > 0:
        return
    del _held[key]
    if entry[0] is not None:  # the file stays (unlinking it could let two writers lock two inodes): unlocked
        os.close(entry[0])  # it is stale by construction, and the next writer takes it over
    else:  # pragma: no cover - without flock the file is the lock
        (key / LOCK_NAME).unlink(missing_ok=True)
