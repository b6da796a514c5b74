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
