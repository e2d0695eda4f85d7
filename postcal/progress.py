"""One-line progress on stderr for the long stages of a solve (the block adjustments and their
factorisations).

Off by default (a library call prints nothing); the command line switches it on with
:func:`enable` unless ``-q``, and ``postcal batch`` keeps it off (its jobs have their own bar).
Even when on, a line is written only where stderr is a terminal, and only for a stage that has
run for :data:`DELAY` seconds or is large (:data:`LARGE` models and more: each of its
factorisations may take seconds).  The line is rewritten in place (carriage return) and cleared
when the stage ends, so nothing is left in a log.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

__all__ = ["DELAY", "LARGE", "enable", "enabled", "stage"]

DELAY = 3.0  # s: a stage shows its line once it has run this long
LARGE = 2000  # models: an adjustment of this many shows its line from the start

_state = {"on": False}


def enable(on: bool = True) -> None:
    """Switch the progress lines on (the command line, unless -q) or off."""
    _state["on"] = bool(on)


def enabled() -> bool:
    """True where a progress line would be written: switched on and stderr a terminal."""
    if not _state["on"]:
        return False
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced or closed stream
        return False


@contextmanager
def stage(label: str, large: bool = False) -> Iterator[Callable[[str], None]]:
    """A stage with a progress line: yields ``say(detail)``, which writes ``label: detail``
    over the previous line where :func:`enabled` and the stage is ``large`` or has run for
    :data:`DELAY` s; the line is cleared at the end of the stage."""
    start = time.monotonic()
    shown = [0]  # width of the line on the terminal (0: nothing shown)

    def say(detail: str) -> None:
        if not enabled() or not (large or shown[0] or time.monotonic() - start >= DELAY):
            return
        text = f"postcal: {label}: {detail}"[:119]
        sys.stderr.write("\r" + text.ljust(shown[0]))
        sys.stderr.flush()
        shown[0] = max(shown[0], len(text))

    try:
        yield say
    finally:
        if shown[0]:
            sys.stderr.write("\r" + " " * shown[0] + "\r")
            sys.stderr.flush()
