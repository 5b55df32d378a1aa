"""Logging of the lab: one ``piezo_env`` logger hierarchy, set up by ``piezo-lab -v/-q``.

What a command *asked for* (tables, metrics, verdicts) is printed on stdout; everything about the
run (which files were written, what is being loaded, warnings, progress summaries) goes through
these loggers to stderr, so ``piezo-lab evaluate > table.txt`` keeps only the table.
``piezo-lab -q`` shows warnings and errors only (and no progress), ``-v`` adds debug lines. As a
library the lab configures nothing: a program that imports it sees its warnings through Python's
default handler, and its INFO lines only if it sets up logging itself.
"""

from __future__ import annotations

import logging
import sys

ROOT = "piezo_env"


def get_logger(name: str) -> logging.Logger:
    """The logger of a module, inside the ``piezo_env`` hierarchy: ``piezo_env.*`` names as they
    are, the lab's other packages (``tuners``, ``baselines``) as ``piezo_env.tuners.bo`` etc., so
    that ``-v``/``-q`` reach them too."""
    return logging.getLogger(name if name == ROOT or name.startswith(ROOT + ".") else f"{ROOT}.{name}")


class _StderrHandler(logging.StreamHandler):
    """A handler on whatever ``sys.stderr`` is when the record comes (a redirect, pytest's capture),
    which steps around a live progress bar on the same terminal."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):  # StreamHandler.__init__ sets it: always sys.stderr here
        pass

    def emit(self, record):
        from .progress import live_line_cleared

        with live_line_cleared():
            super().emit(record)


class _PlainFormatter(logging.Formatter):
    """``message`` at INFO, ``warning: message`` at WARNING (``debug:``, ``error:`` likewise); with
    ``verbose``, each line starts with the seconds since start and the logger's name."""

    def __init__(self, verbose: bool = False):
        super().__init__("%(message)s")
        self.verbose = verbose

    def format(self, record):
        text = super().format(record)
        if record.levelno != logging.INFO:
            text = f"{record.levelname.lower()}: {text}"
        if self.verbose:
            text = f"{record.relativeCreated / 1000:8.3f} s {record.name}: {text}"
        return text


def configure(level: int = logging.INFO) -> None:
    """Send the ``piezo_env`` loggers at ``level`` and above to stderr, plain lines without
    timestamps (with the time and the logger's name at DEBUG). Called by ``piezo-lab`` for every
    command; calling it again replaces the handler (no line is printed twice)."""
    root = logging.getLogger(ROOT)
    for h in list(root.handlers):
        if isinstance(h, _StderrHandler):
            root.removeHandler(h)
    h = _StderrHandler()
    h.setFormatter(_PlainFormatter(verbose=level <= logging.DEBUG))
    root.addHandler(h)
    root.setLevel(level)
    root.propagate = False  # a handler on the root logger (a program's basicConfig) would repeat each line
