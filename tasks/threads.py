"""Work on many items in threads, for the steps whose library calls release the GIL."""
from __future__ import annotations

import itertools
import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable, Iterator

CORES = os.cpu_count() or 1  # what the steps below size their threads by


def map_in_threads(function: Callable, items: Iterable, threads: int) -> Iterator:
    """`function(item)` for each item, `threads` at a time, yielded in the order of `items`.

    At most `threads` items are started ahead of the one the caller takes, so results do not pile
    up behind a slow caller, and an error, Ctrl-C or a caller that stops early leaves only those to
    finish: the others are never started."""
    items = iter(items)
    if threads <= 1:
        yield from map(function, items)
        return
    with ThreadPoolExecutor(max_workers=threads) as pool:
        started = deque(pool.submit(function, item) for item in itertools.islice(items, threads))
        try:
            while started:
                result = started.popleft().result()
                started.extend(pool.submit(function, item) for item in itertools.islice(items, 1))
                yield result
        finally:
            for future in started:
                future.cancel()
