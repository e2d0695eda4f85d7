"""Factorisation of the sparse symmetric positive definite systems of the block adjustment.

The reduced model system of the independent-model adjustment (7 or 12 unknowns per model,
couplings between models that share points) is banded along the strips and coupled across them.
Its factorisation used to be SuperLU in the natural order, which costs the square of the number
of models per strip; this module orders the unknowns first (once per sparsity pattern: the
ordering is reused over the Gauss-Newton iterations) and then factorises with one of

* ``"banded"``: a band-reducing order and LAPACK's banded Cholesky (dpbtrf) -- the fastest
  where the band is narrow (strips of up to a few hundred models, or few strips), pure scipy.
  The order is the narrower of reverse Cuthill-McKee and Cuthill-McKee rooted at the far edge
  of the pattern (about half RCM's band on a block of strips), found on the graph of the
  models when the caller gives each unknown's model (``groups``);
* ``"cholmod"``: CHOLMOD's supernodal Cholesky N = P^T L L^T P in an approximate minimum degree
  (AMD) order, through the optional ``cvxopt`` package (``pip install -e '.[cholmod]'``: a
  wheel that bundles CHOLMOD and OpenBLAS, no compiler or system library needed) -- for blocks
  long in both directions, where any band is wide (100 x 100 models with 12 unknowns each:
  3-5 s instead of 19-37 s with SuperLU, half its memory);
* ``"superlu"``: SuperLU in its minimum-degree order (MMD on A^T + A), symmetric mode without
  pivoting -- what a wide band takes when cvxopt is not installed, pure scipy.

``"auto"`` (the default) takes ``"banded"`` while its band storage stays under
:data:`BAND_BYTES` and its work n (b + 1)^2 under :data:`BAND_WORK` (n unknowns, band b), else
``"cholmod"`` if cvxopt is installed and ``"superlu"`` if not (said once on stderr, through the
``postcal`` logger).  Every factor gives the pivots D of N = L D L^T for the rank check
(:meth:`Factor.weak`), its :class:`FactorInfo` (library, ordering, method) for the report, and
the diagonal blocks of N^-1 (:meth:`Factor.inverse_blocks`: Takahashi's recurrences on the
supernodes of the triangular factor, without forming N^-1).  The measurements behind the
choice are in the README (Benchmark), docs/validation.md section 7 and ``bench/bench_factor.py``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from .ordering import (
    Ordering,
    SingularError,
    as_csc,
    band_scatter,
    cholmod_options,
    ordering_for,
    pattern_key,
    remember,
    say_once,
)
from .supernodes import Supernodes, band_supernodes, csc_supernodes, takahashi


@dataclass(frozen=True)
class FactorInfo:
    """What factorised the model system, for the report's ``solver`` section.

    ``library``: the code that did it (with its version); ``ordering``: the elimination order;
    ``method``: "banded", "cholmod" or "superlu"; ``unknowns``: n; ``factor_entries``: the
    entries stored for the factor (the band storage n (b + 1) for "banded", nnz(L + U) for
    SuperLU; None for CHOLMOD, whose binding does not tell).
    """

    library: str
    ordering: str
    method: str
    unknowns: int
    factor_entries: int | None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return asdict(self)


def _library(method: str) -> str:
    import scipy

    if method == "banded":
        return f"LAPACK dpbtrf (scipy {scipy.__version__})"
    if method == "superlu":
        return f"SuperLU (scipy {scipy.__version__})"
    import cvxopt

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
        self.info = FactorInfo(_library(self.method), ordering.name, self.method, self.n,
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


def factorize(N: sp.spmatrix, ordering: Ordering | None = None, method: str = "auto",
              groups: np.ndarray | None = None) -> Factor:
    """Factorise the sparse symmetric positive definite ``N``.

    Parameters
    ----------
    N : sparse matrix (n, n)
        Symmetric (both triangles stored), positive definite.
    ordering : Ordering, optional
        From :func:`analyse` on the same pattern; by default taken from a small cache keyed by
        the pattern, so that repeated factorisations of one pattern order it once.
    method : str
        For :func:`analyse` when ``ordering`` is not given.
    groups : array (n,) of int, optional
        For :func:`analyse` when ``ordering`` is not given: unknowns that share their
        couplings (e.g. those of one model), ordered as one.

    Returns
    -------
    Factor

    Raises
    ------
    SingularError
        When the factorisation breaks down (a pivot not positive, or exactly zero).
    """
    N = as_csc(N)
    if N.shape[0] != N.shape[1]:
        raise ValueError(f"not a square matrix: {N.shape}")
    cached = ordering is None
    if ordering is None:
        ordering = ordering_for(N, method, groups)
    elif ordering.n != N.shape[0] or ordering.key != pattern_key(N):
        raise ValueError("the ordering was made for another sparsity pattern")
    diag = N.diagonal()
    if ordering.n == 0:
        return Factor(ordering, diag, np.zeros(0), lambda B: np.zeros(B.shape))
    if ordering.method == "banded":
        return _banded(N, ordering, diag)
    if ordering.method == "superlu":
        f = _superlu(N, ordering, diag)
        if cached and ordering.perm is None:  # keep SuperLU's order for this pattern
            remember(N, method, groups, f.ordering)
        return f
    if ordering.method == "cholmod":
        return _cholmod(N, ordering, diag)
    raise ValueError(f"unknown method {ordering.method!r}")


def _banded(N: sp.csc_matrix, o: Ordering, diag: np.ndarray) -> Factor:
    p, n, bw = o.perm, o.n, o.bandwidth
    assert p is not None  # a banded ordering always has its permutation
    src, dst = o.scatter if o.scatter is not None else band_scatter(N, p, bw)
    ab = np.zeros((bw + 1, n), order="F")  # LAPACK lower band storage: ab[i - j, j] = A[i, j]
    ab.reshape(-1, order="F")[dst] = N.data[src]
    try:
        cb = sla.cholesky_banded(ab, lower=True, overwrite_ab=True, check_finite=False)
    except np.linalg.LinAlgError as exc:
        # "k-th leading minor not positive definite": the k-th unknown in elimination order
        k = [int(s) for s in str(exc).replace("-", " ").split() if s.isdigit()]
        bad = p[[k[0] - 1]] if k and 0 < k[0] <= n else None
        raise SingularError(f"not positive definite ({exc})", bad) from None
    piv = np.empty(n)
    piv[p] = cb[0] ** 2  # D of L D L^T = squared diagonal of the Cholesky factor

    def solve(B: np.ndarray) -> np.ndarray:
        X = np.empty_like(B)
        X[p] = sla.cho_solve_banded((cb, True), B[p], check_finite=False)
        return X

    def lower(B: np.ndarray) -> np.ndarray:
        Y, info = sla.lapack.dtbtrs(cb, np.asfortranarray(B[p]), uplo="L", trans="N", diag="N",
                                    overwrite_b=1)
        if info != 0:  # a zero pivot: factorize() would have raised
            raise SingularError(f"triangular solve failed (info {info})")
        out: np.ndarray = Y
        return out

    return Factor(o, diag, piv, solve, lower, cb.size, lambda: band_supernodes(cb, p))


def _superlu(N: sp.csc_matrix, o: Ordering, diag: np.ndarray) -> Factor:
    import scipy.sparse.linalg as spla

    # symmetric mode without pivoting (diag_pivot_thresh=0): perm_r == perm_c, and U's diagonal
    # is D of L D L^T
    opts = {"SymmetricMode": True}
    try:
        if o.perm is None:  # the first of this pattern: SuperLU's MMD order (scipy gives no
            # ordering alone), then the same path as every later factorisation, so that the
            # result is a function of the matrix only, not of what was factorised before
            mmd = spla.splu(N, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=opts)
            # column i of the matrix factorised is eliminated at position perm_c[i]
            o = Ordering(o.n, o.method, np.argsort(mmd.perm_c).astype(np.intp), -1, o.key,
                         name=o.name)
            del mmd
        perm = o.perm
        assert perm is not None
        lu = spla.splu(N[perm][:, perm].tocsc(), permc_spec="NATURAL", diag_pivot_thresh=0.0,
                       options=opts)
    except RuntimeError as exc:  # "Factor is exactly singular"
        raise SingularError(f"not positive definite ({exc})") from None
    piv = np.empty(o.n)
    piv[perm[np.argsort(lu.perm_c)]] = lu.U.diagonal()

    def solve(B: np.ndarray) -> np.ndarray:
        X = np.empty_like(B)
        X[perm] = lu.solve(np.ascontiguousarray(B[perm]))
        return X

    return Factor(o, diag, piv, solve, entries=lu.L.nnz + lu.U.nnz)


def _cholmod(N: sp.csc_matrix, o: Ordering, diag: np.ndarray) -> Factor:
    """CHOLMOD's supernodal N = P^T L L^T P in the ordering's (AMD) order, through cvxopt."""
    from cvxopt import matrix

    cholmod = cholmod_options()
    A, src = o.template
    assert o.perm is not None
    perm = o.perm
    values = np.ascontiguousarray(N.data[src])
    pm = matrix(perm.astype(np.int64))

    def numeric() -> Any:
        A.V = matrix(values)
        F = cholmod.symbolic(A, p=pm)
        try:
            cholmod.numeric(A, F)
        except ArithmeticError as exc:  # the column (elimination order) whose pivot is not > 0
            k = int(exc.args[0]) if exc.args and isinstance(exc.args[0], int) else -1
            bad = perm[[k]] if 0 <= k < o.n else None
            raise SingularError(f"not positive definite at unknown {perm[k] if bad is not None else '?'} "
                                "(CHOLMOD)", bad) from None
        return F

    state: dict[str, Any] = {"F": numeric()}
    d = np.asarray(cholmod.diag(state["F"])).ravel()
    piv = np.empty(o.n)
    piv[perm] = d ** 2  # D of L D L^T = squared diagonal of the supernodal Cholesky factor

    def factor() -> Any:
        if state["F"] is None:  # given up to the selected inverse: factorised again
            cholmod_options()
            state["F"] = numeric()
        return state["F"]

    def solve(B: np.ndarray) -> np.ndarray:
        F = factor()
        cholmod_options()
        X = matrix(np.array(B, dtype=float, order="F").reshape(o.n, -1))
        cholmod.solve(F, X)
        return np.asarray(X).reshape(B.shape)

    def supernodes() -> Supernodes:
        # cvxopt gives L only by converting the factor itself (it is left symbolic): the next
        # solve factorises again
        F = factor()
        cholmod_options()
        L = cholmod.getfactor(F)
        state["F"] = None
        indptr, indices, data = (np.asarray(x).ravel() for x in L.CCS)
        del L
        return csc_supernodes(indptr, indices, data, perm)

    return Factor(o, diag, piv, solve, supernodes=supernodes)


