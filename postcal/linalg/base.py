"""The interface of every factor of the model system: :class:`Factor` (solves, B^T N^-1 B, the
pivots of the rank check, the diagonal blocks of N^-1) and :class:`FactorInfo` (what made it).

The methods that make factors are in :mod:`postcal.linalg.sparse` (banded, CHOLMOD, SuperLU) and
:mod:`postcal.linalg.subblocks` (sub-blocks of strips with their interface last).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .ordering import Ordering, say_once
from .supernodes import Supernodes, takahashi

__all__ = ["Factor", "FactorInfo", "library"]


@dataclass(frozen=True)
class FactorInfo:
    """What factorised the model system, for the report's ``solver`` section.

    ``library``: the code that did it (with its version); ``ordering``: the elimination order;
    ``method``: "banded", "cholmod", "superlu" or "subblocks"; ``unknowns``: n;
    ``factor_entries``: the entries stored for the factor (the band storage n (b + 1) for
    "banded", nnz(L + U) for SuperLU, the panels held and the interface for "subblocks"; None
    for CHOLMOD, whose binding does not tell).
    """

    library: str
    ordering: str
    method: str
    unknowns: int
    factor_entries: int | None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return asdict(self)


def library(method: str) -> str:
    """The code behind ``method``, with its version, for :class:`FactorInfo`."""
    import scipy

    if method == "banded":
        return f"LAPACK dpbtrf (scipy {scipy.__version__})"
    if method == "superlu":
        return f"SuperLU (scipy {scipy.__version__})"
    import cvxopt

    if method == "subblocks":
        return (f"CHOLMOD supernodal (cvxopt {cvxopt.__version__}) per sub-block, LAPACK "
                f"(scipy {scipy.__version__}) for the interface")
    return f"CHOLMOD supernodal (cvxopt {cvxopt.__version__})"


class Factor:
    """Cholesky-type factor of an SPD matrix N: solves, the pivots of the rank check, the
    diagonal blocks of N^-1 and what made it (:attr:`info`)."""

    def __init__(self, ordering: Ordering, diag: np.ndarray, pivots: np.ndarray | None,
                 solver: Callable[[np.ndarray], np.ndarray],
                 lower: Callable[[np.ndarray], np.ndarray] | None = None,
                 entries: int | None = None,
                 supernodes: Callable[[], Supernodes | None] | None = None) -> None:
        self.ordering = ordering
        self.method = ordering.method
        self.n = ordering.n
        self._diag = diag  # diagonal of N (original numbering)
        self._pivots = pivots  # pivot of each unknown (original numbering), or None
        self._solve = solver
        # Y = L^-1 P B with N = P^T L L^T P, where the method gives its triangular factor
        self._lower = lower
        # the supernodes of L for the selected inverse (None: solves instead)
        self._supernodes = supernodes
        self.info = FactorInfo(library(self.method), ordering.name, self.method, self.n,
                               None if entries is None else int(entries))
        if self.n:
            say_once("used:" + self.method, logging.INFO,
                      f"model system of {self.n:,} unknowns: {self.info.library}, ordered by "
                      f"{self.info.ordering or 'its own order'}")

    def solve(self, B: np.ndarray) -> np.ndarray:
        """x = N^-1 B for a vector (n,) or a matrix (n, k) of right-hand sides."""
        B = np.asarray(B, dtype=float)
        if B.shape[0] != self.n:
            raise ValueError(f"right-hand side has {B.shape[0]} rows, the matrix {self.n}")
        if B.size == 0:
            return np.zeros(B.shape)
        return np.asarray(self._solve(B))

    def quadratic(self, B: np.ndarray) -> np.ndarray:
        """B^T N^-1 B (k, k) for a matrix (n, k).

        With a triangular factor (banded) it is Y^T Y with Y = L^-1 P B: one triangular solve
        per column instead of two, and every column in one LAPACK call.
        """
        B = np.asarray(B, dtype=float)
        if B.ndim != 2 or B.shape[0] != self.n:
            raise ValueError(f"need a matrix of {self.n} rows, not shape {B.shape}")
        if B.size == 0:
            return np.zeros((B.shape[1], B.shape[1]))
        if self._lower is None:
            Q = B.T @ self._solve(B)
        else:
            Y = self._lower(B)
            Q = Y.T @ Y
        out: np.ndarray = 0.5 * (Q + Q.T)
        return out

    def inverse_blocks(self, starts: np.ndarray, size: int) -> np.ndarray:
        """Diagonal blocks of N^-1: (k, size, size), block i at the unknowns starts[i] ...
        starts[i] + size - 1 (original numbering).

        With a triangular factor (banded, CHOLMOD) these are selected elements of
        Z = N^-1 found by Takahashi's recurrences on the supernodes of L, from the last to the
        first: for a supernode of columns J, with the rows R below them in the pattern of L,

            Lbar = L_RJ L_JJ^-1,   Z_RJ = -Z_RR Lbar,   Z_JJ = (L_JJ L_JJ^T)^-1 - Lbar^T Z_RJ

        (Z_RR is known: R is a clique of the filled graph, eliminated later).  Only the entries
        of Z on the pattern of L are formed (in the elimination order; each supernode's block is
        dropped once the last supernode that reads it is done), about the work of a
        factorisation.  Blocks whose unknowns are not all coupled in N, and SuperLU's factor,
        take solves with unit vectors instead, ``size`` columns per block.

        Parameters
        ----------
        starts : array (k,) of int
            First unknown of each block.
        size : int
            Unknowns per block (e.g. 7 or 12, a model's).

        Returns
        -------
        array (k, size, size)
            Symmetric blocks of N^-1, in the units of N^-1 (the inverse of N's units).
        """
        starts = np.asarray(starts, dtype=np.int64).reshape(-1)
        size = int(size)
        if size < 1:
            raise ValueError(f"block size must be at least 1, not {size}")
        if starts.size and (starts.min() < 0 or starts.max() + size > self.n):
            raise ValueError(f"blocks of {size} unknowns at {starts.min()}..{starts.max()} do not fit "
                             f"in the {self.n} unknowns")
        return self.inverse_sets(starts[:, None] + np.arange(size))

    def inverse_sets(self, U: np.ndarray) -> np.ndarray:
        """Blocks N^-1[U_i, U_i] (k, size, size) for sets of unknowns U (k, size), original
        numbering, in any order within a set: with a triangular factor by Takahashi's
        recurrences where every pair of a set lies in the pattern of L (e.g. the unknowns of two
        models coupled in N), else by solves (see :meth:`inverse_blocks`)."""
        U = np.asarray(U, dtype=np.int64)
        k, size = U.shape
        out = np.empty((k, size, size))
        if k == 0:
            return out
        todo = np.ones(k, dtype=bool)
        sn = self._supernodes() if self._supernodes is not None else None
        if sn is not None:
            inv = np.empty(self.n, dtype=np.int64)
            inv[sn.perm] = np.arange(self.n)
            got, ok = takahashi(sn, inv[U])
            out[ok] = got[ok]
            todo = ~ok
        if todo.any():
            out[todo] = self._inverse_by_solves(U[todo])
        sym: np.ndarray = 0.5 * (out + out.transpose(0, 2, 1))
        return sym

    def _inverse_by_solves(self, U: np.ndarray, columns: int = 240) -> np.ndarray:
        """Blocks N^-1[U_i, U_i] by solves with the unit vectors of the unknowns, a chunk of
        about ``columns`` at a time."""
        k, size = U.shape
        out = np.empty((k, size, size))
        per = max(1, columns // size)
        for i0 in range(0, k, per):
            blocks = U[i0:i0 + per]
            cols = blocks.ravel()
            E = np.zeros((self.n, cols.size))
            E[cols, np.arange(cols.size)] = 1.0
            X = self.solve(E)
            m = blocks.shape[0]
            # block j: rows U_j of the columns j*size ... (j+1)*size-1
            out[i0:i0 + m] = X[blocks[:, :, None],
                               (np.arange(m)[:, None] * size + np.arange(size))[:, None, :]]
        return out

    def diagonal(self) -> np.ndarray:
        """The diagonal of N (original numbering)."""
        return self._diag

    def pivots(self) -> np.ndarray | None:
        """Pivot of each unknown (original numbering; D of N = L D L^T in the elimination
        order: for a Cholesky factor the squared diagonal of L), or None where the method does
        not give them."""
        return self._pivots

    def weak(self, tol: float = 1e-14) -> np.ndarray:
        """Unknowns (original numbering, ascending) whose pivot is below ``tol`` times their
        own diagonal: not determined by the others (a singular or nearly singular system).

        Each pivot is compared with the diagonal of its own unknown because the scales of the
        unknowns (shifts, rotations, scale) differ by orders of magnitude.
        """
        if self._pivots is None:
            return np.zeros(0, dtype=int)
        rel = np.abs(self._pivots) / np.maximum(np.abs(self._diag), 1e-300)
        return np.flatnonzero(rel < tol)
