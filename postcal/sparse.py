"""Factorisation of the sparse symmetric positive definite systems of the block adjustment.

The reduced model system of the independent-model adjustment (7 unknowns per model, couplings
between models that share points) is banded along the strips and coupled across them.  Its
factorisation used to be SuperLU in the natural order, which costs the square of the number of
models per strip; this module orders the unknowns first (once per sparsity pattern: the ordering
is reused over the Gauss-Newton iterations) and then factorises with one of

* ``"banded"``: a band-reducing order and LAPACK's banded Cholesky (dpbtrf) -- the fastest
  where the band is narrow (strips of up to a few hundred models, or few strips), pure scipy.
  The order is the narrower of reverse Cuthill-McKee and Cuthill-McKee rooted at the far edge
  of the pattern (about half RCM's band on a block of strips), found on the graph of the
  models when the caller gives each unknown's model (``groups``);
* ``"superlu"``: SuperLU in its minimum-degree order (MMD on A^T + A), symmetric mode without
  pivoting -- for blocks that are long in both directions, where any band is wide, pure scipy;
* ``"cholmod"``: CHOLMOD's supernodal Cholesky through the optional ``cholespy`` wheel, used
  only when asked for (it does not give the pivots, so the rank check is limited to CHOLMOD's
  own "not positive definite").

``"auto"`` (the default) takes ``"banded"`` when its band storage stays under
:data:`BAND_BYTES` and ``"superlu"`` otherwise.  The measurements behind the choice are in the
README (Benchmark) and ``bench/bench_factor.py``.
"""

from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

METHODS = ("auto", "banded", "superlu", "cholmod")
ENV = "POSTCAL_FACTOR"  # overrides the method of "auto" (e.g. for benchmarks)
BAND_BYTES = 768 * 2**20  # banded storage above this: the band is too wide, use SuperLU
_CACHE_SIZE = 8
EDGE_CM_BAND = 2**20  # band entries of RCM above which the edge-rooted order is tried too


class SingularError(ValueError):
    """The matrix is not (numerically) positive definite.

    ``unknowns`` holds the unknowns (original numbering) at which the factorisation broke down,
    when the method can tell.
    """

    def __init__(self, message: str, unknowns: np.ndarray | None = None) -> None:
        super().__init__(message)
        self.unknowns = np.zeros(0, dtype=int) if unknowns is None else np.asarray(unknowns)


@dataclass(frozen=True)
class Ordering:
    """Symbolic analysis of one sparsity pattern: the method and the elimination order.

    ``perm[i]`` is the original unknown eliminated i-th (None: "superlu" before its first
    factorisation, which takes SuperLU's own minimum-degree order; "cholmod" orders itself);
    ``bandwidth`` is that of the permuted pattern (for "banded").
    """

    n: int
    method: str
    perm: np.ndarray | None
    bandwidth: int
    key: bytes  # digest of the pattern it was made for
    # "banded": positions in N.data of the lower triangle and their flat (Fortran-order) index in
    # the band storage; fixed by the pattern, so each factorisation is one gather-scatter
    scatter: tuple[np.ndarray, np.ndarray] | None = None


def _pattern_key(N: sp.csc_matrix) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    h.update(np.asarray(N.shape, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(N.indptr).tobytes())
    h.update(np.ascontiguousarray(N.indices).tobytes())
    return h.digest()


def _bandwidth(N: sp.spmatrix, perm: np.ndarray) -> int:
    """Bandwidth of N permuted by ``perm``: the largest |i - j| of an entry (CSC/CSR arrays
    directly, per column by reduceat: no COO copy of the pattern)."""
    N = N if sp.isspmatrix_csc(N) or sp.isspmatrix_csr(N) else sp.csc_matrix(N)
    inv = np.empty_like(perm)
    inv[perm] = np.arange(perm.size)
    live = np.flatnonzero(np.diff(N.indptr))  # columns (rows, CSR) with entries
    if live.size == 0:
        return 0
    at = inv[N.indices]
    lo = np.minimum.reduceat(at, N.indptr[live])
    hi = np.maximum.reduceat(at, N.indptr[live])
    own = inv[live]
    return int(max((hi - own).max(), (own - lo).max(), 0))


def _csc(N: Any) -> sp.csc_matrix:
    N = sp.csc_matrix(N)
    if not N.has_sorted_indices:
        N = N.sorted_indices()
    return N


def analyse(N: sp.spmatrix, method: str = "auto", groups: np.ndarray | None = None) -> Ordering:
    """Order the unknowns of the symmetric pattern of ``N`` and choose the method.

    Parameters
    ----------
    N : sparse matrix (n, n)
        Only its pattern matters (it must be symmetric).
    method : {"auto", "banded", "superlu", "cholmod"}
        "auto": banded Cholesky if the band of the reverse Cuthill-McKee order fits in
        :data:`BAND_BYTES`, else SuperLU; ``$POSTCAL_FACTOR`` overrides "auto".
    groups : array (n,) of int, optional
        The group of each unknown (e.g. its model): the banded order is then found on the
        graph of the groups (one node per group: the 12 unknowns of a model share their
        couplings) and each group's unknowns kept together, in their own order -- the same
        band for a fraction of the work.

    Returns
    -------
    Ordering
        Reusable by :func:`factorize` for every matrix of the same pattern.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    N = _csc(N)
    n = N.shape[0]
    if method == "auto":
        method = os.environ.get(ENV, "auto")
        if method not in METHODS:
            raise ValueError(f"${ENV} must be one of {METHODS}, not {method!r}")
    perm, bw = None, -1
    if method in ("auto", "banded"):
        if groups is not None and n:
            perm = _grouped_order(N, np.asarray(groups))
            bw = _bandwidth(N, perm)
        else:
            perm, bw = _band_order(N, lambda bw: n * (bw + 1) > EDGE_CM_BAND)
        if method == "auto":
            method = "banded" if 8 * n * (bw + 1) <= BAND_BYTES else "superlu"
    if method != "banded" or perm is None:
        # superlu: its MMD order comes from the first factorisation (scipy does not expose the
        # ordering alone), which factorize() keeps for the next ones
        return Ordering(n, method, None, bw, _pattern_key(N))
    return Ordering(n, method, perm, bw, _pattern_key(N), _band_scatter(N, perm, bw))


def _bfs_levels(N: sp.csc_matrix, roots: np.ndarray) -> np.ndarray:
    """Breadth-first distance (number of edges) of every unknown from the set ``roots``
    (-1: not reached)."""
    n = N.shape[0]
    dist = np.full(n, -1, dtype=np.int64)
    dist[roots] = 0
    front, level = np.asarray(roots), 0
    indptr, indices = N.indptr, N.indices
    while front.size:
        level += 1
        nbr = indices[_ranges(indptr[front], indptr[front + 1])]
        nbr = np.unique(nbr[dist[nbr] < 0])
        dist[nbr] = level
        front = nbr
    return dist


def _ranges(start: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """Concatenation of arange(start[i], stop[i]) over i (vectorised)."""
    length = stop - start
    total = int(length.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offs = np.repeat(start - np.concatenate([[0], np.cumsum(length)[:-1]]), length)
    out: np.ndarray = np.arange(total, dtype=np.int64) + offs
    return out


def _edge_rooted_cm(N: sp.csc_matrix) -> np.ndarray | None:
    """Cuthill-McKee order whose first level is the whole far edge of the graph.

    RCM starts from one (pseudo-peripheral) unknown, and on a block of strips its levels are
    diagonals about two strips of models wide.  Here the first level is the set of unknowns
    farthest from a peripheral one (on a block longer across the strips than along them: the
    last strip), ordered along itself; each following level is ordered by its earliest
    neighbour in the level before (Cuthill-McKee), so the band is about one level.
    None for a disconnected or trivial pattern (RCM is kept).
    """
    n = N.shape[0]
    if n < 3:
        return None
    deg = np.diff(N.indptr)
    d0 = _bfs_levels(N, np.array([int(np.argmin(deg))]))
    if (d0 < 0).any():
        return None  # disconnected (e.g. independent strips): RCM orders each component
    start = int(np.argmax(d0))  # a peripheral unknown
    d1 = _bfs_levels(N, np.array([start]))
    edge = np.flatnonzero(d1 == d1.max())  # the far edge: every unknown at the largest distance
    # order the edge along itself: by the distance from one of its ends
    d2 = _bfs_levels(N, edge[:1])
    end = edge[int(np.argmax(d2[edge]))]
    d3 = _bfs_levels(N, np.array([end]))
    level = _bfs_levels(N, edge)
    pos = np.full(n, n, dtype=np.int64)  # position in the order (n: not yet placed)
    first = edge[np.lexsort((deg[edge], d3[edge]))]
    pos[first] = np.arange(first.size)
    placed = first.size
    order = np.argsort(level, kind="stable")
    bounds = np.searchsorted(level[order], np.arange(int(level.max()) + 2))
    for lv in range(1, int(level.max()) + 1):
        nodes = order[bounds[lv]:bounds[lv + 1]]
        cnt = deg[nodes]
        nb = N.indices[_ranges(N.indptr[nodes], N.indptr[nodes + 1])]
        # earliest placed neighbour (every node of a level has one in the level before)
        starts = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        key = np.minimum.reduceat(pos[nb], starts)
        nodes = nodes[np.lexsort((nodes, cnt, key))]
        pos[nodes] = placed + np.arange(nodes.size)
        placed += nodes.size
    perm = np.empty(n, dtype=np.intp)
    perm[pos] = np.arange(n)
    return perm


def _band_order(N: sp.csc_matrix, try_edge: Callable[[int], bool]) -> tuple[np.ndarray, int]:
    """Reverse Cuthill-McKee, or Cuthill-McKee rooted at the far edge of the pattern where
    ``try_edge(RCM's band)`` and its band is narrower: up to half RCM's band on a block of
    strips (the factorisation costs the band squared).  Returns the order and its band."""
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    perm = np.asarray(reverse_cuthill_mckee(N, symmetric_mode=True), dtype=np.intp)
    bw = _bandwidth(N, perm) if N.shape[0] else 0
    edge = _edge_rooted_cm(N) if try_edge(bw) else None
    if edge is not None:
        bw_edge = _bandwidth(N, edge)
        if bw_edge < bw:
            perm, bw = edge, bw_edge
    return perm, bw


def _grouped_order(N: sp.csc_matrix, groups: np.ndarray) -> np.ndarray:
    """The band order of the quotient graph of ``groups`` (two groups adjacent where any of
    their unknowns are), expanded to the unknowns: each group's together, in their order."""
    n = N.shape[0]
    if groups.shape != (n,):
        raise ValueError(f"groups must have one entry per unknown ({n}), not shape {groups.shape}")
    _, g = np.unique(groups, return_inverse=True)
    n_g = int(g.max()) + 1
    member = sp.csr_matrix((np.ones(n), (np.arange(n), g)), shape=(n, n_g))
    pattern = sp.csc_matrix((np.ones(N.indices.size), N.indices, N.indptr), shape=N.shape)
    Q = _csc(member.T @ pattern @ member)
    qperm, _ = _band_order(Q, lambda bw: True)  # a few thousand nodes: both orders are cheap
    rank = np.empty(n_g, dtype=np.int64)
    rank[qperm] = np.arange(n_g)
    perm: np.ndarray = np.lexsort((np.arange(n), rank[g])).astype(np.intp)
    return perm


def _band_scatter(N: sp.csc_matrix, perm: np.ndarray, bw: int) -> tuple[np.ndarray, np.ndarray]:
    """Where each lower-triangle entry of N goes in LAPACK's lower band storage of the permuted
    matrix: ab[i - j, j] = A[i, j] (ab of shape (bw + 1, n) in Fortran order, as dpbtrf reads
    it: no copy in the wrapper)."""
    inv = np.empty(perm.size, dtype=np.int64)
    inv[perm] = np.arange(perm.size)
    # in the stored order (N.data read in sequence; a model's columns are consecutive in the
    # band too): faster to fill than sorted by the destination, and no sort
    c = np.repeat(inv, np.diff(N.indptr))
    r = inv[N.indices]
    src = np.flatnonzero(r >= c)
    c = c[src]
    return src, (r[src] - c) + (bw + 1) * c


_orderings: OrderedDict[bytes, Ordering] = OrderedDict()


def _cache_key(N: sp.csc_matrix, method: str, groups: np.ndarray | None = None) -> bytes:
    key = _pattern_key(N) + method.encode()
    if groups is not None:
        key += hashlib.blake2b(np.ascontiguousarray(groups, dtype=np.int64).tobytes(),
                               digest_size=16).digest()
    return key


def _ordering_for(N: sp.csc_matrix, method: str, groups: np.ndarray | None = None) -> Ordering:
    """The cached ordering of N's pattern (the Gauss-Newton iterations share it)."""
    key = _cache_key(N, method, groups)
    o = _orderings.get(key)
    if o is None:
        o = analyse(N, method, groups)
        _orderings[key] = o
        while len(_orderings) > _CACHE_SIZE:
            _orderings.popitem(last=False)
    else:
        _orderings.move_to_end(key)
    return o


class Factor:
    """Cholesky-type factor of an SPD matrix: solves and the pivots of the rank check."""

    def __init__(self, ordering: Ordering, diag: np.ndarray, pivots: np.ndarray | None,
                 solver: Callable[[np.ndarray], np.ndarray],
                 lower: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        self.ordering = ordering
        self.method = ordering.method
        self.n = ordering.n
        self._diag = diag  # diagonal of N (original numbering)
        self._pivots = pivots  # pivot of each unknown (original numbering), or None
        self._solve = solver
        # Y = L^-1 P B with N = P^T L L^T P, where the method gives its triangular factor
        self._lower = lower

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

    def pivots(self) -> np.ndarray | None:
        """Pivot of each unknown (original numbering; D of N = L D L^T in the elimination
        order), or None where the method does not give them (cholmod)."""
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
    N = _csc(N)
    if N.shape[0] != N.shape[1]:
        raise ValueError(f"not a square matrix: {N.shape}")
    cached = ordering is None
    if ordering is None:
        ordering = _ordering_for(N, method, groups)
    elif ordering.n != N.shape[0] or ordering.key != _pattern_key(N):
        raise ValueError("the ordering was made for another sparsity pattern")
    diag = N.diagonal()
    if ordering.n == 0:
        return Factor(ordering, diag, np.zeros(0), lambda B: np.zeros(B.shape))
    if ordering.method == "banded":
        return _banded(N, ordering, diag)
    if ordering.method == "superlu":
        f = _superlu(N, ordering, diag)
        if cached and ordering.perm is None:  # keep SuperLU's order for this pattern
            _orderings[_cache_key(N, method, groups)] = f.ordering
        return f
    if ordering.method == "cholmod":
        return _cholmod(N, ordering, diag)
    raise ValueError(f"unknown method {ordering.method!r}")


def _banded(N: sp.csc_matrix, o: Ordering, diag: np.ndarray) -> Factor:
    p, n, bw = o.perm, o.n, o.bandwidth
    assert p is not None  # a banded ordering always has its permutation
    src, dst = o.scatter if o.scatter is not None else _band_scatter(N, p, bw)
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

    return Factor(o, diag, piv, solve, lower)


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
            o = Ordering(o.n, o.method, np.argsort(mmd.perm_c).astype(np.intp), -1, o.key)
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

    return Factor(o, diag, piv, solve)


def _cholmod(N: sp.csc_matrix, o: Ordering, diag: np.ndarray) -> Factor:
    try:
        import cholespy
    except ImportError:
        raise ImportError("method 'cholmod' needs the cholespy package (pip install cholespy)") from None
    try:
        s = cholespy.CholeskySolverD(o.n, N.indptr.astype(np.int32), N.indices.astype(np.int32),
                                     np.ascontiguousarray(N.data, dtype=float),
                                     cholespy.MatrixType.CSC)
    except (RuntimeError, ValueError) as exc:
        raise SingularError(f"not positive definite ({exc})") from None

    def solve(B: np.ndarray) -> np.ndarray:
        B = np.ascontiguousarray(B)
        X = np.empty_like(B)
        s.solve(B, X)
        return X

    return Factor(o, diag, None, solve)
