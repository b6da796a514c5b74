"""Runs of the studies, spread over processes."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any


def run_each(
    fn: Callable[[Any], Any], items: Sequence[Any], workers: int | None = None
) -> Iterator[tuple[Any, Any]]:
    """``(item, fn(item))`` for every item, as each run finishes, in ``workers``
    processes (default one per core, at most one per item; 1: in this process, in
    order). ``fn`` and the items must pickle. The pool is shut down however the caller
    stops reading."""
    workers = workers or min(len(items), os.cpu_count() or 1)
    if workers <= 1:
        for item in items:
            yield item, fn(item)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(fn, item): item for item in items}
        for future in as_completed(futures):
            yield futures[future], future.result()


class Workers:
    """A pool of ``workers`` processes kept for many batches (a search's candidates come a
    few at a time; a pool per batch would pay its start-up each time); 1: in this
    process. Use as a context manager."""

    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers or os.cpu_count() or 1
        self._pool = ProcessPoolExecutor(self.workers) if self.workers > 1 else None

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
        """``[fn(item) for item in items]``, spread over the pool, in order."""
        if self._pool is None or len(items) <= 1:
            return [fn(item) for item in items]
        return list(self._pool.map(fn, items))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None

    def __enter__(self) -> Workers:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
