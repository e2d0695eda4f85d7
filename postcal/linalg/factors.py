"""The record of the solver of a solve, and statistics from a factor.

:func:`recording` collects, for one solve, the numeric factorisations of the reduced model systems
(the ``solver`` section of report.json: the library and ordering of the largest system, how many
factorisations, its unknowns).
"""

from __future__ import annotations

import contextvars
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from ..results.records import SolverRecord

if TYPE_CHECKING:  # scipy.sparse only where a factor is made: not for the direct method
    from .sparse import Factor

__all__ = ["SolverLog", "recording", "record_adjustment", "record_factorisation"]

# what the methods of postcal.linalg.sparse are, for the record
LIBRARY = {"banded": "LAPACK dpbtrf (scipy.linalg.cholesky_banded)",
           "superlu": "SuperLU (scipy.sparse.linalg.splu)",
           "cholmod": "CHOLMOD",
           "subblocks": "CHOLMOD per sub-block, LAPACK for the interface"}
ORDERING = {"banded": "Cuthill-McKee on the graph of the models (reverse, or rooted at the far edge)",
            "superlu": "multiple minimum degree (MMD on A^T + A)",
            "cholmod": "CHOLMOD's own (AMD / METIS)",
            "subblocks": "sub-blocks of consecutive strips (AMD in each), their separators last"}


@dataclass
class SolverLog:
    """The factorisations of one solve, collected while it runs (:func:`recording`)."""

    factorisations: int = 0  # numeric factorisations of a reduced model system
    unknowns: int = 0  # those of the largest system
    method: str | None = None  # its postcal.linalg.sparse method
    bandwidth: int | None = None  # its band ("banded")
    adjustments: list[tuple[str, int, int]] = field(default_factory=list)

    def record(self) -> SolverRecord:
        """The ``solver`` section of report.json."""
        m = self.method
        adj = tuple(self.adjustments)
        if m is None:
            return SolverRecord(None, None, None, self.factorisations, 0, None, adj)
        return SolverRecord(LIBRARY.get(m, m), m, ORDERING.get(m), self.factorisations,
                            self.unknowns, self.bandwidth, adj)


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


def record_adjustment(what: str, factorisations: int, iterations: int) -> None:
    """Note one adjustment of the solve: what it was, its factorisations and iterations."""
    rec = _current.get()
    if rec is not None:
        rec.adjustments.append((what, factorisations, iterations))


def record_factorisation(lu: Factor) -> None:
    """Count one numeric factorisation of ``lu.n`` unknowns (method ``lu.method``)."""
    rec = _current.get()
    if rec is None:
        return
    rec.factorisations += 1
    if rec.method is None or lu.n >= rec.unknowns:
        rec.unknowns, rec.method = lu.n, lu.method
        rec.bandwidth = lu.ordering.bandwidth if lu.method == "banded" else None

