"""The log a person reads: the stages' own lines beside Luigi's, and one line for a user's mistake.

The stages log their steps and progress on the `semantic_photogrammetry` logger, printed in
Luigi's format. Luigi logs a failing task (and an error while creating tasks from the command
line) with its traceback on the `luigi-interface` logger. When the error, or one it was raised from, is one of
ours that already says what is wrong and what to do (`data.io.USER_FACING_ERRORS`), the filter
drops the traceback and keeps that message; any other error keeps its traceback for a bug report.
"""
from __future__ import annotations

import contextlib
import logging
import sys

import luigi

from data.io import USER_FACING_ERRORS


def user_facing(error: BaseException | None) -> BaseException | None:
    """The user-facing error in an exception's chain (its causes and contexts), or None."""
    seen = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, USER_FACING_ERRORS):
            return error
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return None


class CleanErrors(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and record.exc_info[1] is not None:
            error = user_facing(record.exc_info[1])
            if error is not None:
                task = next((arg for arg in record.args or () if isinstance(arg, luigi.Task)), None)
                if task is not None:  # the task's family, not its twenty parameters
                    prefix = f"{task.get_task_family()} failed"
                elif record.getMessage().startswith("Uncaught exception"):
                    prefix = "cannot start"
                else:
                    prefix = record.getMessage()
                record.msg, record.args = "%s: %s", (prefix, error)
                record.exc_info = record.exc_text = None
        return True


def _interrupted_in_one_line(kind, error, trace, default=sys.excepthook) -> None:
    """Ctrl-C is what a person does, not a fault: one line instead of Python's traceback (the
    interpreter still exits as interrupted, status 130). Every other error keeps the default."""
    if issubclass(kind, KeyboardInterrupt):
        print("interrupted (Ctrl-C): the stages already finished are kept and no half-built one counts as "
              "done; run the same command again to resume", file=sys.stderr)
        return
    default(kind, error, trace)


def install_logging() -> None:
    if sys.excepthook is sys.__excepthook__:
        sys.excepthook = _interrupted_in_one_line
    luigi_logger = logging.getLogger("luigi-interface")
    if not any(isinstance(f, CleanErrors) for f in luigi_logger.filters):
        luigi_logger.addFilter(CleanErrors())
    ours = logging.getLogger("semantic_photogrammetry")
    if not ours.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
        ours.addHandler(handler)
        ours.setLevel(logging.INFO)
        ours.propagate = False


class StatusRelay(logging.Handler):
    """The stages' log lines as a task's status message in luigid: a batch runs each dataset's
    stages in a scheduler of its own inside the worker (so that one failure is recorded, not
    raised), which luigid cannot see; this shows where that dataset is ("mvs: 8/13 depth maps,
    ETA 8.0 s")."""

    def __init__(self, task: luigi.Task):
        super().__init__(logging.INFO)
        self.task = task

    def emit(self, record: logging.LogRecord) -> None:
        if self.task.set_status_message is not None:  # None unless a Luigi worker runs the task
            self.task.set_status_message(record.getMessage())

    @contextlib.contextmanager
    def attached(self):
        logger = logging.getLogger("semantic_photogrammetry")
        logger.addHandler(self)
        try:
            yield
        finally:
            logger.removeHandler(self)
