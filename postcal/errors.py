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


@contextlib.contextmanager
def naming(source: str) -> Iterator[None]:
    """Errors of a computation on ``source`` name it (e.g. "no tie pairs", "singular")."""
    try:
        yield
    except (InputError, ComputationError) as exc:
        if source and source not in str(exc):
            raise type(exc)(f"{source}: {exc}") from None
        raise
