"""What a `collect` run shows and keeps: one live progress bar, log lines above it, the full log on disk.

The log records of a run go two ways:
- to the console handlers already set up (the CLI's: INFO, or WARNING with --quiet), redirected through
  `tqdm.write` while the bar is shown (`tqdm.contrib.logging.logging_redirect_tqdm`), so a line is
  printed above the bar and the bar is drawn again under it instead of being left behind;
- to `<run>/collect.log` (appended to on resume), every record the loggers let through, with timestamps.
  The CLI lets all of ours through (`ciuav.*`, `collector.*`: DEBUG): the planner's per-seed lines and such are in
  the file only.
"""

from __future__ import annotations

import contextlib
import logging
import sys
from pathlib import Path

LOG_NAME = "collect.log"
_FILE_FORMAT = "%(asctime)s.%(msecs)03d %(levelname)-7s %(name)s: %(message)s"


def _on_console(handler: logging.Handler) -> bool:
    return isinstance(handler, logging.StreamHandler) and handler.stream in (sys.stdout, sys.stderr)


class RunConsole:
    """The progress bar of one collect segment and the run's log file; `close()` undoes both."""

    def __init__(self, run_dir: Path, total: int, done: int, bar: bool = True):
        self._file = logging.FileHandler(Path(run_dir) / LOG_NAME, mode="a", encoding="utf-8")
        self._file.setLevel(logging.DEBUG)
        self._file.setFormatter(logging.Formatter(_FILE_FORMAT, datefmt="%Y-%m-%d %H:%M:%S"))
        logging.getLogger().addHandler(self._file)
        self._stack = contextlib.ExitStack()
        self.bar = None
        if bar:
            from tqdm import tqdm
            from tqdm.contrib.logging import logging_redirect_tqdm

            # disable=None: no bar when stderr is not a terminal (a pipe or a file gets the log lines only).
            self.bar = tqdm(total=total, initial=done, unit="pt", desc="points", file=sys.stderr,
                            dynamic_ncols=True, disable=None)
            if not self.bar.disable and any(_on_console(h) for h in logging.getLogger().handlers):
                # (without a console handler the redirect would add one: a library caller gets no new output)
                self._stack.enter_context(logging_redirect_tqdm())

    def update(self, n_done: int, n_total: int) -> None:
        if self.bar is not None:
            self.bar.update(n_done - self.bar.n)

    def close(self) -> None:
        self._stack.close()  # the console handlers as they were, before the bar goes
        if self.bar is not None:
            self.bar.close()
        logging.getLogger().removeHandler(self._file)
        self._file.close()
