"""How far a long step of a stage is (its images, pairs, depth maps) and when it will end.

One `Progress` per step is the `progress(done, total, message)` callback that the cores take, so
they stay free of Luigi. A person at a terminal sees one live line per stage, rewritten in place
('\\r') and replaced by a log line when the step ends; a cron job or a log file gets plain lines on
the `semantic_photogrammetry` logger for the first item, at most every `LOG_EVERY_S` after it, and
at the end. luigid's UI gets the percentage and a status message with the ETA: each update is an
RPC, so at most every `SCHEDULER_EVERY_S`, and always for the last item.
"""
from __future__ import annotations

import logging
import shutil
import sys
import time
from typing import Callable, TextIO

log = logging.getLogger("semantic_photogrammetry")

LOG_EVERY_S = 10.0       # without a terminal, a progress line at most this often
SCHEDULER_EVERY_S = 1.0  # luigid's percentage and status message at most this often
LIVE_EVERY_S = 0.1       # the live line at most this often (a thousand pairs need not draw a thousand times)

def duration(seconds: float) -> str:
    """"4.2 s", "45 s", "1 min 05 s", "2 h 03 min": as a person reads an ETA."""
    if seconds < 9.95:
        return f"{max(seconds, 0):.1f} s"
    seconds = round(seconds)
    if seconds < 60:
        return f"{seconds} s"
    minutes, seconds = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes} min {seconds:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


def terminal() -> TextIO | None:
    """stderr where a person watches it (a live line); None under cron or into a file (log lines)."""
    return sys.stderr if sys.stderr.isatty() else None


class Progress:
    """The progress of one step: `progress(done, total, message)` after each item (absolute
    counts, so a core may report the same count twice with a new message), or `advance()`.

    `scheduler(percentage, status_message)` reaches luigid; `live` is the terminal's stream for the
    live line, None for log lines. The step ends when `done` reaches `total`, or at `done()` (also
    the end of a `with` block) for a step that ends short of it; later calls are ignored.
    """

    def __init__(self, stage: str, what: str, total: int = 0,
                 scheduler: Callable[[float, str], None] | None = None, live: TextIO | None = None,
                 clock: Callable[[], float] = time.monotonic, log_every: float = LOG_EVERY_S):
        self.stage, self.what, self.total = stage, what, total
        self.scheduler, self.live, self.clock, self.log_every = scheduler, live, clock, log_every
        self.count, self.message = 0, ""
        self.started = clock()
        self.logged_at: float | None = None  # the last log line for an item
        self.sent_at: float | None = None    # the last scheduler update, and for which count
        self.sent_count: tuple[int, int] | None = None
        self.line_width = 0                  # of the live line now on the terminal
        self.drawn_at: float | None = None   # and when it was drawn
        self.finished = False

    def __call__(self, done: int, total: int, message: str = "") -> None:
        if self.finished:
            return
        self.count, self.total, self.message = done, total, message
        now = self.clock()
        if self.live is not None:
            if self.drawn_at is None or now - self.drawn_at >= LIVE_EVERY_S:
                self._draw(now)
        elif 0 < done < total and (self.logged_at is None or now - self.logged_at >= self.log_every):
            self.logged_at = now  # the first item, then every `log_every`; `done()` logs the last
            log.info("%s: %s", self.stage, self.status(now))
        if self.scheduler is not None and (self.sent_at is None or done >= total
                                           or now - self.sent_at >= SCHEDULER_EVERY_S):
            self._send(now)
        if done >= total:
            self.done()

    def advance(self, n: int = 1, message: str = "") -> None:
        self(self.count + n, self.total, message)

    def done(self) -> None:
        """End the step: clear the live line, log the final one, and tell the scheduler."""
        if self.finished:
            return
        self.finished = True
        now = self.clock()
        if self.live is not None and self.line_width:
            self.live.write("\r" + " " * self.line_width + "\r")
            self.live.flush()
        log.info("%s: %s", self.stage, self.status(now))
        if self.scheduler is not None and self.sent_count != (self.count, self.total):
            self._send(now)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc_info) -> None:
        self.done()

    def rate(self, now: float) -> float | None:
        """Items per second so far; None before the first."""
        elapsed = now - self.started
        return self.count / elapsed if self.count > 0 and elapsed > 0 else None

    def eta(self, now: float) -> float | None:
        """Seconds left at the rate so far; None before the first item."""
        rate = self.rate(now)
        return None if rate is None else max(self.total - self.count, 0) / rate

    def status(self, now: float) -> str:
        """"12/40 depth maps, ETA 1 min 05 s (depth map 0011: 2048 px)"; at the end "in 1 min 20 s"."""
        text = f"{self.count}/{self.total} {self.what}"
        eta = self.eta(now)
        if self.finished or self.count >= self.total:
            text += f" in {duration(now - self.started)}"
        elif eta is not None:
            text += f", ETA {duration(eta)}"
        return f"{text} ({self.message})" if self.message else text

    def _draw(self, now: float) -> None:
        width = shutil.get_terminal_size().columns - 1  # a wrapped line could not be rewritten
        line = f"{self.stage}: {self.status(now)}"[:width].ljust(self.line_width)  # over the last one
        self.live.write("\r" + line)
        self.live.flush()
        self.line_width, self.drawn_at = len(line), now

    def _send(self, now: float) -> None:
        self.sent_at, self.sent_count = now, (self.count, self.total)
        self.scheduler(round(100 * self.count / self.total, 1) if self.total else 100.0, self.status(now))
