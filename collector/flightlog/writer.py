"""The flight log's writer thread: every Rerun call runs here, never on the control thread.

The control loop hands finished batches to `LogWriter.submit`, which never blocks: a full queue drops
the batch and counts it. The first error from the SDK or the disk (ENOSPC, a dead file writer, a sink
that raises) stops the flight log for good, with its reason, and the flight goes on. A watchdog notices
a writer that hangs inside the SDK (a sink stuck on a full or lost disk): logging stops, nothing waits
on it, and `close` gives up after its timeout instead of hanging the end of the mission.
"""

from __future__ import annotations

import errno
import logging
import queue
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path

log = logging.getLogger("ciuav.flightlog")

_STOP = object()


class LogWriter:
    """One daemon thread running submitted Rerun calls in order, behind a bounded queue."""

    def __init__(self, flush: Callable[[float], None] | None = None, *, finish: Callable[[], None] | None = None,
                 path: Path | None = None, maxsize: int = 64, watchdog_s: float = 10.0,
                 flush_every_s: float = 1.0, flush_timeout_s: float = 5.0):
        """`flush(timeout_s)` pushes what was logged to the sink and raises if the sink failed (Rerun's
        `RecordingStream.flush`); it runs on the writer thread at most every `flush_every_s` seconds, and
        `finish()` (closing the sinks) once at the end. `path` is the file written, named when logging stops."""
        self._flush, self._finish, self.path = flush, finish, path
        self.watchdog_s, self.flush_every_s, self.flush_timeout_s = watchdog_s, flush_every_s, flush_timeout_s
        self._q: queue.Queue = queue.Queue(maxsize=maxsize)
        self.dropped = 0  # batches not written: queue full, or logging stopped
        self.written = 0
        self.error: str | None = None  # why logging stopped, once it did
        self._busy_since: float | None = None
        self._last_flush = time.monotonic()
        self._lock = threading.Lock()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="flightlog-writer", daemon=True)
        self._thread.start()

    @property
    def stuck(self) -> bool:
        """The thread is still inside a call after `close` gave up on it."""
        return self._thread.is_alive() and self._closing


    def submit(self, fn: Callable[..., object], *args: object) -> bool:
        """Queue `fn(*args)` for the writer thread; False (and counted) when it was dropped."""
        if self.error is None:
            busy = self._busy_since
            if busy is not None and time.monotonic() - busy > self.watchdog_s:
                self.stop(f"the writer has been stuck in the Rerun SDK for over {self.watchdog_s:.0f} s "
                           "(a sink blocked on a full or lost disk?)")
        if self.error is not None:
            self.dropped += 1
            return False
        try:
            self._q.put_nowait((fn, args))
            return True
        except queue.Full:
            self.dropped += 1
            return False

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is _STOP:
                self._close_sinks()
                return
            if self.error is not None:
                self.dropped += 1
                continue
            fn, args = item
            self._busy_since = time.monotonic()
            try:
                fn(*args)
                self.written += 1
                if self._flush is not None and time.monotonic() - self._last_flush >= self.flush_every_s:
                    self._flush(self.flush_timeout_s)
                    self._last_flush = time.monotonic()
            except Exception as e:  # noqa: BLE001 - any failure of the log must not reach the flight
                self.stop(self._describe(e))
            finally:
                self._busy_since = None

    def _describe(self, e: BaseException) -> str:
        """The SDK hides the ENOSPC behind "File-writer thread shut down prematurely": say so when the disk
        under the log is (nearly) full."""
        text = f"{type(e).__name__}: {e}"
        if isinstance(e, OSError) and e.errno == errno.ENOSPC:
            return f"disk full (ENOSPC) writing {self.path}: {text}"
        if self.path is not None:
            try:
                free = shutil.disk_usage(self.path.parent).free
            except OSError:
                free = None
            if free is not None and free < 1 << 20:
                return f"disk full ({free} bytes free under {self.path.parent}, ENOSPC): {text}"
        return text

    def stop(self, reason: str) -> None:
        """Stop logging for good (first reason wins); the flight is not affected."""
        with self._lock:
            if self.error is not None:
                return
            self.error = reason
        log.warning("flight log stopped (the flight is not affected): %s", reason)

    def _close_sinks(self) -> None:
        self._busy_since = time.monotonic()
        try:
            if self._flush is not None and self.error is None:
                self._flush(self.flush_timeout_s)
        except Exception as e:  # noqa: BLE001
            self.stop(self._describe(e))
        try:
            if self._finish is not None:
                self._finish()
        except Exception as e:  # noqa: BLE001
            self.stop(self._describe(e))
        self._busy_since = None

    def close(self, timeout_s: float = 10.0) -> bool:
        """Write what is queued, flush and close the sinks on the writer thread; False if logging failed or
        did not finish within `timeout_s` (a stuck sink: the daemon thread is abandoned, not waited for)."""
        deadline = time.monotonic() + timeout_s
        self._closing = True
        while self._thread.is_alive() and time.monotonic() < deadline:
            try:
                self._q.put(_STOP, timeout=0.1)
                break
            except queue.Full:
                continue
        self._thread.join(max(0.0, deadline - time.monotonic()))
        if self._thread.is_alive():
            self.stop(f"the writer did not finish within {timeout_s:.0f} s at the end of the flight")
            return False
        return self.error is None
