"""The record of the solver of a solve, and statistics from a factor.

:func:`recording` collects, for one solve, the numeric factorisations of the reduced model systems
(the ``solver`` section of report.json: the library and ordering of the largest system, how many
factorisations, its unknowns); :func:`inverse_blocks` gives diagonal blocks of N^-1 from a
factor: by the factor's own selected inverse where :mod:`postcal.linalg.sparse` has one
(``Factor.inverse_blocks``), else by solves with unit vectors, never as a dense inverse.
"""

from __future__ import annotations

import contextvars
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..core.records import SolverRecord

if TYPE_CHECKING:  # scipy.sparse only where a factor is made: not for the direct method
    from .sparse import Factor

__all__ = ["SolverLog", "inverse_blocks", "recording", "record_factorisation"]

# what the methods of postcal.linalg.sparse are, for the record
LIBRARY = {"banded": "LAPACK dpbtrf (scipy.linalg.cholesky_banded)",
           "superlu": "SuperLU (scipy.sparse.linalg.splu)",
           "cholmod": "CHOLMOD"}
ORDERING = {"banded": "Cuthill-McKee on the graph of the models (reverse, or rooted at the far edge)",
            "superlu": "multiple minimum degree (MMD on A^T + A)",
            "cholmod": "CHOLMOD's own (AMD / METIS)"}


@dataclass
class SolverLog:
    """The factorisations of one solve, collected while it runs (:func:`recording`)."""

    factorisations: int = 0  # numeric factorisations of a reduced model system
    unknowns: int = 0  # those of the largest system
    method: str | None = None  # its postcal.linalg.sparse method
    bandwidth: int | None = None  # its band ("banded")

    def record(self) -> SolverRecord:
        """The ``solver`` section of report.json."""
        m = self.method
        if m is None:
            return SolverRecord(None, None, None, self.factorisations, 0)
        return SolverRecord(LIBRARY.get(m, m), m, ORDERING.get(m), self.factorisations,
                            self.unknowns, self.bandwidth)


_current: contextvars.ContextVar[SolverLog | None] = contextvars.ContextVar(
    "postcal_solver_log", default=None)


@contextmanager
def recording() -> Iterator[SolverLog]:
    """Collect the factorisations made inside the ``with`` block (this thread or task)."""
    rec = SolverLog()
    token = _current.set(rec)
    try:
        yield rec
    finally:
        _current.reset(token)


def record_factorisation(lu: Factor) -> None:
    """Count one numeric factorisation of ``lu.n`` unknowns (method ``lu.method``)."""
    rec = _current.get()
    if rec is None:
        return
    rec.factorisations += 1
    if rec.method is None or lu.n >= rec.unknowns:
        rec.unknowns, rec.method = lu.n, lu.method
        rec.bandwidth = lu.ordering.bandwidth if lu.method == "banded" else None


def inverse_blocks(lu: Factor, starts: np.ndarray, size: int) -> np.ndarray:
    """Diagonal blocks of N^-1: (len(starts), size, size), block i at unknowns
    starts[i] .. starts[i] + size - 1.

    Uses the factor's selected inverse (``Factor.inverse_blocks``) where the factor has one;
    else solves with the unit vectors of the blocks' unknowns, ``size`` right-hand sides per
    block, in chunks (the cost of a solve per unknown asked for)."""
    starts = np.asarray(starts, dtype=np.int64)
    if hasattr(lu, "inverse_blocks"):  # the selected inverse of postcal.linalg.sparse, where it is
        out: np.ndarray = np.asarray(lu.inverse_blocks(starts, size))
        return out
    n = lu.n
    res = np.zeros((starts.size, size, size))
    per = max(1, 512 // max(size, 1))  # blocks per chunk of right-hand sides
    for c0 in range(0, starts.size, per):
        s = starts[c0:c0 + per]
        cols = (s[:, None] + np.arange(size)).ravel()
        E = np.zeros((n, cols.size))
        E[cols, np.arange(cols.size)] = 1.0
        X = lu.solve(E)  # (n, len(s) * size)
        blk = X[cols].reshape(s.size, size, s.size, size)
        res[c0:c0 + s.size] = blk[np.arange(s.size), :, np.arange(s.size), :]
    return res
