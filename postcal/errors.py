"""Exceptions and warnings of postcal.

Two families of errors matter to a user:

* :class:`InputError` -- the input (block file, control file, configuration, options) is wrong.
  The message names the file, the row or ids, and what to do.  The CLI exits with status 2.
* :class:`ComputationError` -- the input is valid but the requested computation cannot be done
  (e.g. nothing is estimable).  The CLI exits with status 1.

Warnings derive from :class:`PostcalWarning` so that a pipeline can filter them as a group.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


class PostcalError(Exception):
    """Base class of all postcal errors."""


class InputError(PostcalError, ValueError):
    """Invalid input: a file, a configuration key or an option."""


class ComputationError(PostcalError, RuntimeError):
    """Valid input for which the requested computation cannot be carried out."""


class PostcalWarning(UserWarning):
    """Base class of postcal warnings."""


class EstimabilityWarning(PostcalWarning):
    """A requested parameter is not determined by the data."""


class CongruencyWarning(PostcalWarning):
    """A strip's parameters differ significantly from the rest of the block."""


class DataWarning(PostcalWarning):
    """Something in the data is unusual but not fatal (e.g. a tie point seen in one model)."""


class CorrelationWarning(PostcalWarning):
    """Two estimated parameters are correlated above the configured limit."""


class BlunderWarning(PostcalWarning):
    """Data snooping rejected observations as gross errors."""


def printable(text: str) -> str:
    """``text`` safe to print and to write as UTF-8: the bytes of a file name that are not UTF-8
    (which Python holds as lone surrogates, ``os.fsdecode``) shown as ``\\xf6``.

    A name that is valid UTF-8 is returned unchanged; ``bl\\udcf6ck.csv`` becomes
    ``bl\\xf6ck.csv``, the escape of the byte the file system holds.
    """
    if text.isascii():
        return text
    try:
        raw = text.encode("utf-8", "surrogateescape")
    except UnicodeEncodeError:  # a surrogate that no byte gave: escaped as it is
        return text.encode("utf-8", "backslashreplace").decode("utf-8")
    return raw.decode("utf-8", "backslashreplace")


@contextlib.contextmanager
def naming(source: str) -> Iterator[None]:
    """Errors of a computation on ``source`` name it (e.g. "no tie pairs", "singular")."""
    try:
        yield
    except (InputError, ComputationError) as exc:
        if source and source not in str(exc):
            raise type(exc)(f"{source}: {exc}") from None
        raise
