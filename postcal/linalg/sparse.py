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

* ``"subblocks"``: for the largest blocks (above :data:`SUBBLOCKS_ABOVE` unknowns, where one
  CHOLMOD factor would not fit the memory target: 9.8 GB at 100,000 models), sub-blocks of
  consecutive strips, each factorised by CHOLMOD with its boundary last, and the interface of
  the separators between them (:mod:`postcal.linalg.subblocks`).

``"auto"`` (the default) takes ``"banded"`` while its band storage stays under
:data:`BAND_BYTES` and its work n (b + 1)^2 under :data:`BAND_WORK` (n unknowns, band b), else
``"cholmod"`` if cvxopt is installed (``"subblocks"`` above :data:`SUBBLOCKS_ABOVE` unknowns
when the caller gives the groups) and ``"superlu"`` if not (said once on stderr, through the
``postcal`` logger).  Every factor gives the pivots D of N = L D L^T for the rank check
(:meth:`Factor.weak`), its :class:`FactorInfo` (library, ordering, method) for the report, and
the diagonal blocks of N^-1 (:meth:`Factor.inverse_blocks`: Takahashi's recurrences on the
supernodes of the triangular factor, without forming N^-1).  The measurements behind the
choice are in the README (Benchmark), docs/validation.md section 7 and ``bench/bench_factor.py``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from .base import Factor, FactorInfo
from .ordering import (
    Ordering,
    SingularError,
    as_csc,
    band_scatter,
    cholmod_options,
    ordering_for,
    pattern_key,
    remember,
)
from .subblocks import factorize_subblocks
from .supernodes import Supernodes, band_supernodes, csc_supernodes

__all__ = ["Factor", "FactorInfo", "SingularError", "factorize"]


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
    if ordering.method == "subblocks":
        return factorize_subblocks(N, ordering, diag)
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


