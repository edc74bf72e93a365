"""How the ``logosp`` logger writes: one plain line per record on stderr.

The command line and the jobs call :func:`configure_logging` once at start (``--log-level``);
library code only creates loggers under ``logosp.`` and never configures them, so a program
that embeds logosp keeps its own logging setup.
"""

from __future__ import annotations

import logging
import sys

__all__ = ["LOG_LEVELS", "configure_logging"]

#: The levels ``--log-level`` accepts, most verbose first.
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")

_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
_DATEFMT = "%Y-%m-%d %H:%M:%S"


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is when a record is emitted.

    A handler that kept the stream of its creation would write into a closed file once the
    caller swaps stderr (pytest's capture, ``contextlib.redirect_stderr``, a job runner that
    tees its output).
    """

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):  # StreamHandler.__init__ and setStream assign it: ignored
        pass


class _OneLineFormatter(logging.Formatter):
    """A record as one line: a message's own line breaks become `` | `` and an exception
    is summarised as ``(ExcType: message)`` on the same line (no traceback, no source
    lines), so a job log reads, and greps, one record per line. An error that stops a
    command is not logged but raised, and keeps its traceback (or, for logosp's own errors,
    the one-line message the command line prints)."""

    def __init__(self):
        super().__init__(_FORMAT, _DATEFMT)

    def format(self, record: logging.LogRecord) -> str:
        saved = record.msg, record.args, record.exc_info, record.exc_text, record.stack_info
        try:
            msg = record.getMessage()
            exc = record.exc_info
            if exc and exc[1] is not None:
                text = str(exc[1]).strip()
                msg += f" ({exc[0].__name__}" + (f": {text}" if text else "") + ")"
            record.msg, record.args = " | ".join(msg.splitlines()) or msg, None
            record.exc_info, record.exc_text, record.stack_info = None, None, None
            return super().format(record)
        finally:
            record.msg, record.args, record.exc_info, record.exc_text, record.stack_info = saved


def configure_logging(level: str | int = "INFO") -> logging.Logger:
    """Send the ``logosp`` logger's records of ``level`` and above to stderr, one line each.

    Parameters
    ----------
    level : {"DEBUG", "INFO", "WARNING", "ERROR"} or int, default="INFO"
        Case-insensitive name, or a :mod:`logging` level number.

    Returns
    -------
    logging.Logger
        The ``logosp`` logger.

    Raises
    ------
    ValueError
        ``level`` is not one of :data:`LOG_LEVELS` (or a level number).

    Notes
    -----
    Calling it again replaces the handler it installed (never a second copy, so no record
    is printed twice) and sets the new level. Records still propagate to the root logger,
    so a handler the caller put there (pytest's ``caplog``, an application's own setup) sees
    them too; the command line installs none there.
    """
    if isinstance(level, str):
        name = level.strip().upper()
        if name not in LOG_LEVELS:
            raise ValueError(f"log level: expected one of {', '.join(LOG_LEVELS)}, got "
                             f"{level!r}")
        number = getattr(logging, name)
    else:
        number = int(level)
    logger = logging.getLogger("logosp")
    for h in list(logger.handlers):
        if getattr(h, "_logosp_cli", False):
            logger.removeHandler(h)
    handler = _StderrHandler()
    handler._logosp_cli = True
    handler.setFormatter(_OneLineFormatter())
    logger.addHandler(handler)
    logger.setLevel(number)
    return logger
