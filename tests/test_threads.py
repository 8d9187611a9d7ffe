"""tasks.threads: work in threads, in order, stopped without waiting for the rest."""
from __future__ import annotations

import threading
import time

import pytest

from tasks.threads import map_in_threads

pytestmark = pytest.mark.slow  # end-to-end runs and real data: `make quick` leaves them out


def _recording(fail_at=None):
    started, lock = [], threading.Lock()

    def work(item):
        with lock:
            started.append(item)
        time.sleep(0.01 * (item % 3))
        if item == fail_at:
            raise OSError("No space left on device")
        return item * item

    return work, started


def test_results_come_in_the_order_of_the_items():
    work, started = _recording()
    assert list(map_in_threads(work, range(7), 2)) == [k * k for k in range(7)]
    assert sorted(started) == list(range(7))
    assert list(map_in_threads(work, [2, 1], 1)) == [4, 1]
    assert list(map_in_threads(work, [], 2)) == []


def test_an_error_stops_the_items_not_yet_started():
    """A full disk or Ctrl-C in one image stops the stage within an image or two."""
    work, started = _recording(fail_at=3)
    with pytest.raises(OSError, match="No space"):
        list(map_in_threads(work, range(40), 2))
    assert len(started) <= 3 + 2 + 1  # the items up to the failed one, and those started ahead of it


def test_work_runs_no_further_ahead_of_a_slow_caller_than_the_threads():
    """Results do not pile up behind a caller that is slow to take them, and a caller that
    stops early leaves the rest unstarted."""
    work, started = _recording()
    results = map_in_threads(work, range(40), 2)
    assert next(results) == 0
    time.sleep(0.3)  # time enough for two threads to start every item, were they let
    results.close()
    assert len(started) <= 1 + 2 + 1
    assert set(started) <= {0, 1, 2, 3}
