"""The lab's one progress convention for long commands (``diagnose``, ``evaluate``, ``identify``,
``compare``, ``tune``).

:class:`Progress` draws a live single-line bar on stderr only when stderr is a terminal; otherwise
it writes nothing per update, and one summary line at the end through the ``piezo_env.progress``
logger at INFO (so ``piezo-lab tune 2> log`` gets one line, not one per trial). ``piezo-lab -q``
sets the ``piezo_env`` loggers to WARNING, which turns the bar off as well. ::

    with Progress(total=36, desc="evaluate", unit="episode") as bar:
        for ...:
            ...
            bar.update(3)                 # 3 more episodes done

The summary is logged only when the block ends normally (or is interrupted: then it says how far
it got), so a command that fails half-way still prints just its one error line. No dependency on
tqdm: the bar is a plain carriage-return line.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from contextlib import contextmanager

log = logging.getLogger("piezo_env.progress")

#: the live bar's shortest time between two redraws [s]
REDRAW_S = 0.1
#: width of the bar's filled part, in characters
BAR_WIDTH = 20

#: the bar drawn on the terminal now (at most one: a bar started while another is live is not drawn)
_live: Progress | None = None


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed stream
        return False


def duration_text(seconds: float) -> str:
    """``'4.2 s'``, ``'3 min 12 s'``, ``'1 h 02 min'``."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    if seconds < 60:
        return f"{seconds:.1f} s" if seconds < 10 else f"{seconds:.0f} s"
    m, s = divmod(int(round(seconds)), 60)
    if m < 60:
        return f"{m} min {s:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min"


class Progress:
    """Progress of ``total`` units of work (module doc).

    :param total: units of work expected (may be changed later: ``bar.total = ...``, or by
        :meth:`report`; 0 when the work reports its own total).
    :param desc: what runs, the start of every line (``"tune"``, ``"diagnose"``).
    :param unit: name of one unit, singular (``"trial"``); the lines add an ``s``.
    :param stream: where the live bar is drawn; default ``sys.stderr``. Only a terminal gets one.
    :param enabled: ``False``: nothing at all, neither bar nor summary (``tune --no-progress``).

    ``update(k)`` adds k done units; a caller that knows the count can set ``bar.n`` and call
    :meth:`refresh` (``tune`` with several workers reads it from the storage). :meth:`close`
    (or the end of the ``with`` block) ends the bar and logs the summary.
    """

    def __init__(self, total: int, desc: str, unit: str = "step", *, stream=None, enabled: bool = True):
        global _live
        self.total = max(int(total), 0)
        self.desc, self.unit = desc, unit
        self.n = 0
        self.note = ""
        self.stream = stream if stream is not None else sys.stderr
        # -q (the piezo_env loggers at WARNING) silences progress too
        self.enabled = bool(enabled) and log.isEnabledFor(logging.INFO)
        self.live = self.enabled and _live is None and _is_terminal(self.stream)
        if self.live:
            _live = self
        self._t0 = time.perf_counter()
        self._drawn_at = -math.inf
        self._width = 0            # length of the last line drawn (to blank it on the next)
        self._closed = False
        if self.enabled:
            log.debug(f"{self.desc}: started" + (f", {self.total} {self._units(self.total)} to do" if self.total else ""))

    # ------------------------------------------------------------------ use
    def __enter__(self) -> Progress:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(error=exc_type)

    def update(self, k: int = 1, note: str | None = None) -> None:
        """``k`` more units done; ``note`` (optional) names the last one on the live bar and in -v."""
        self.n += k
        if note is not None:
            self.set_note(note)
        self.refresh()

    def set_note(self, note: str) -> None:
        if note != self.note:
            self.note = note
            if self.enabled:
                log.debug(f"{self.desc}: {self.n}/{self.total} {note}")

    def report(self, done: int, total: int, what: str = "") -> None:
        """The callback form for library functions (``identify_stage(..., progress=bar.report)``):
        ``done`` of ``total`` units finished, the last one being ``what``."""
        self.total, self.n = int(total), int(done)
        if what:
            self.set_note(what)
        self.refresh()

    def refresh(self, force: bool = False) -> None:
        """Redraw the live bar (at most every :data:`REDRAW_S`, and always at the end); off a terminal, nothing."""
        if not self.live or self._closed:
            return
        now = time.perf_counter()
        if force or now - self._drawn_at >= REDRAW_S or self.n >= self.total:
            self._drawn_at = now
            self._draw(self.line())

    def close(self, error: type[BaseException] | None = None) -> None:
        """End the bar: the live line stays on the terminal as the summary; off a terminal, one INFO
        line. ``error``: the exception that ended the work (no summary then, unless it is an interrupt)."""
        global _live
        if self._closed:
            return
        self._closed = True
        if self.live:
            _live = None
            if error is None or issubclass(error, KeyboardInterrupt):
                self._draw(self.line(final=True))
                self._write("\n")
            else:
                self._draw("")       # blank the bar: the error line follows on a clean line
                self._write("\r")
            return
        if not self.enabled:
            return
        if error is None:
            log.info(self.summary())
        elif issubclass(error, KeyboardInterrupt):
            log.info(self.summary() + ", interrupted")
        else:
            log.debug(self.summary() + f", stopped by {error.__name__}")

    # ------------------------------------------------------------------ text
    def elapsed(self) -> float:
        return time.perf_counter() - self._t0

    def _units(self, k) -> str:
        return self.unit if k == 1 else self.unit + "s"

    def summary(self) -> str:
        """``'tune: 2400/2400 trials in 3 min 12 s'``."""
        return f"{self.desc}: {self.n}/{self.total} {self._units(self.total)} in {duration_text(self.elapsed())}"

    def line(self, final: bool = False) -> str:
        """The live bar: ``desc  45% |█████████           | 18/40 steps, 12 s, ~15 s left  note``."""
        frac = min(self.n / self.total, 1.0) if self.total else 0.0
        fill = int(round(frac * BAR_WIDTH))
        el = self.elapsed()
        text = f"{self.desc} {100 * frac:3.0f}% |{'#' * fill}{' ' * (BAR_WIDTH - fill)}| {self.n}/{self.total} " \
               f"{self._units(self.total)}, {duration_text(el)}"
        if not final and 0 < self.n < self.total:
            text += f", ~{duration_text(el * (self.total - self.n) / self.n)} left"
        if self.note and not final:
            text += f"  {self.note}"
        return text[: self._columns() - 1]

    # ------------------------------------------------------------------ terminal
    def _columns(self) -> int:
        try:
            return os.get_terminal_size(self.stream.fileno()).columns or 80
        except (AttributeError, ValueError, OSError):
            return 80

    def _draw(self, text: str) -> None:
        pad = max(self._width - len(text), 0)
        self._write("\r" + text + " " * pad)
        self._width = len(text)

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):  # a terminal that went away: the work goes on without its bar
            self.live = False


def step_counter(progress, total: int):
    """For a library function with a ``progress(done, total, what)`` callback (or None): returns
    ``step(what)``, to call after each of its ``total`` steps."""
    done = [0]

    def step(what: str) -> None:
        done[0] += 1
        if progress is not None:
            progress(done[0], total, what)

    return step


@contextmanager
def live_line_cleared():
    """Blank the live bar (if one is drawn) for a message written to the same terminal, then redraw
    it below the message (the CLI's log handler wraps every record in this)."""
    bar = _live
    if bar is None or bar._closed or not bar._width:
        yield
        return
    bar._draw("")
    bar._write("\r")
    bar._width = 0
    try:
        yield
    finally:
        bar.refresh(force=True)
