"""Training jobs side by side: one single-threaded worker process per core, results as futures."""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from multiprocessing import get_context

import torch
from threadpoolctl import threadpool_limits


def default_jobs() -> int:
    """Worker processes for the trainings: one per core (each trains with one thread), at most 8."""
    return max(1, min(8, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))


def _init_worker() -> None:
    # Small models train faster as one-thread processes side by side than as one process with many threads.
    torch.set_num_threads(1)
    threadpool_limits(1)


class Runner:
    """Runs `fn` jobs in `jobs` worker processes (spawned), or inline when jobs is 1."""

    def __init__(self, fn: Callable, jobs: int):
        self.fn, self.pool = fn, None
        if jobs > 1:
            self.pool = ProcessPoolExecutor(jobs, mp_context=get_context("spawn"), initializer=_init_worker)

    def submit(self, *args, **kwargs) -> Future:
        if self.pool is not None:
            return self.pool.submit(self.fn, *args, **kwargs)
        future: Future = Future()
        future.set_result(self.fn(*args, **kwargs))
        return future

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
