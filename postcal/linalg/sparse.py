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

import hashlib
import importlib.util
import logging
import os
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

METHODS = ("auto", "banded", "superlu", "cholmod")
ENV = "POSTCAL_FACTOR"  # overrides the method of "auto" (e.g. for benchmarks)
BAND_BYTES = 768 * 2**20  # banded storage above this: the band is too wide for "banded"
# "auto": banded while n (b + 1)^2 (its flops, n unknowns, band b) stays under this, else
# CHOLMOD where installed.  Measured on the real reduced systems (bench/bench_factor.py, cpu s,
# 12 unknowns per model): 200 x 25 models (n b^2 = 6.3e9) banded 0.64 s against CHOLMOD 1.28 s;
# 50 x 100 (2.4e10) banded 1.6-1.8 s against 1.2 s; 100 x 100 (6.9e11) CHOLMOD 3.2-4.6 s
BAND_WORK = 1.2e10
_CACHE_SIZE = 8
log = logging.getLogger("postcal")
_said: set[str] = set()  # the solver lines already logged by this process (each said once)
_BAND_PANEL = 4  # the selected inverse of a banded factor: panels of a quarter band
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
    name: str = ""  # the ordering, as the report names it ("AMD", "reverse Cuthill-McKee", ...)
    # "cholmod": the cvxopt matrix of the lower triangle of the pattern (its values are replaced
    # at each factorisation) and the positions in N.data of its entries
    template: Any = None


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
        "auto": banded Cholesky if the band of the band-reducing order fits in
        :data:`BAND_BYTES` and its work n (b + 1)^2 in :data:`BAND_WORK`, else CHOLMOD if cvxopt
        is installed, else SuperLU; ``$POSTCAL_FACTOR`` overrides "auto".
    groups : array (n,) of int, optional
        The group of each unknown (e.g. its model): the banded order is then found on the
        graph of the groups (one node per group: the 12 unknowns of a model share their
        couplings) and each group's unknowns kept together, in their own order -- the same
        band for a fraction of the work.

    Returns
    -------
    Ordering
        Reusable by :func:`factorize` for every matrix of the same pattern.

    Raises
    ------
    ImportError
        For "cholmod" (asked for by name) when cvxopt is not installed.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    N = _csc(N)
    n = N.shape[0]
    if method == "auto":
        method = os.environ.get(ENV) or "auto"  # unset or empty: auto
        if method not in METHODS:
            raise ValueError(f"${ENV} must be one of {METHODS}, not {method!r}")
    if method == "cholmod" and not cholmod_available():
        raise ImportError("method 'cholmod' needs the cvxopt package (pip install cvxopt; in a clone "
                          "pip install -e '.[cholmod]')")
    perm, bw = None, -1
    name = ""
    if method in ("auto", "banded"):
        if groups is not None and n:
            perm = _grouped_order(N, np.asarray(groups))
            bw = _bandwidth(N, perm)
            name = "Cuthill-McKee on the graph of the models"
        else:
            perm, bw = _band_order(N, lambda bw: n * (bw + 1) > EDGE_CM_BAND)
            name = "Cuthill-McKee"
        if method == "auto":
            narrow = 8 * n * (bw + 1) <= BAND_BYTES and n * (bw + 1) ** 2 <= BAND_WORK
            method = "banded" if narrow else "cholmod" if cholmod_available() else "superlu"
            if method == "superlu":
                _say_once("superlu", logging.WARNING,
                          f"postcal: a model system of {n:,} unknowns with a wide band (b = {bw:,}) "
                          "is factorised with SuperLU; CHOLMOD is several times faster and needs half "
                          "the memory: install cvxopt (pip install cvxopt; in a clone pip install -e '.[cholmod]')")
    if method == "banded":
        assert perm is not None
        return Ordering(n, method, perm, bw, _pattern_key(N), _band_scatter(N, perm, bw), name)
    if method == "cholmod":
        return _cholmod_analyse(N, bw)
    # superlu: its MMD order comes from the first factorisation (scipy does not expose the
    # ordering alone), which factorize() keeps for the next ones
    return Ordering(n, method, None, bw, _pattern_key(N), name="MMD on A^T + A (SuperLU)")


def cholmod_available() -> bool:
    """Whether the optional CHOLMOD binding (the cvxopt package) can be imported."""
    global _CHOLMOD
    if _CHOLMOD is None:
        ok = importlib.util.find_spec("cvxopt") is not None
        if ok:
            try:
                import cvxopt.cholmod  # noqa: F401
            except ImportError:  # a broken install: the binary part does not load
                ok = False
        _CHOLMOD = ok
    return _CHOLMOD


_CHOLMOD: bool | None = None


def _say_once(key: str, level: int, message: str) -> None:
    """Log ``message`` on the ``postcal`` logger the first time ``key`` is seen in this process."""
    if key not in _said:
        _said.add(key)
        log.log(level, message)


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
        nbr = indices[concat_ranges(indptr[front], indptr[front + 1])]
        nbr = np.unique(nbr[dist[nbr] < 0])
        dist[nbr] = level
        front = nbr
    return dist


def concat_ranges(start: np.ndarray, stop: np.ndarray) -> np.ndarray:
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
        nb = N.indices[concat_ranges(N.indptr[nodes], N.indptr[nodes + 1])]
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
                 supernodes: Callable[[], _Supernodes | None] | None = None) -> None:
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
            _say_once("used:" + self.method, logging.INFO,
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
        out = np.empty((starts.size, size, size))
        if starts.size == 0:
            return out
        U = starts[:, None] + np.arange(size)  # (k, size) unknowns of each block
        todo = np.ones(starts.size, dtype=bool)
        sn = self._supernodes() if self._supernodes is not None else None
        if sn is not None:
            inv = np.empty(self.n, dtype=np.int64)
            inv[sn.perm] = np.arange(self.n)
            got, ok = _takahashi(sn, inv[U])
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


@dataclass(frozen=True)
class _Supernodes:
    """A lower triangular factor L (elimination order) as dense supernodes, for
    :func:`_takahashi`.

    Supernode s holds the columns bounds[s] ... bounds[s + 1] - 1; ``rows(s)`` its rows in the
    pattern of L (ascending, its own columns first); ``block(s)`` the dense (rows, columns)
    part of L there.  ``perm[i]``: the original unknown eliminated i-th.
    """

    bounds: np.ndarray
    rows: Callable[[int], np.ndarray]
    block: Callable[[int], np.ndarray]
    perm: np.ndarray


def _takahashi(sn: _Supernodes, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blocks Z[Q_i, Q_i] of Z = (L L^T)^-1 (elimination numbering, Q of shape (k, size)) by
    Takahashi's recurrences over the supernodes (see :meth:`Factor.inverse_blocks`).

    Returns the blocks (k, size, size) and which of them were found (a pair of unknowns not in
    the pattern of L is not: its block is left to solves).
    """
    from scipy.linalg import lapack

    bounds = sn.bounds
    nsup = bounds.size - 1
    snode = np.repeat(np.arange(nsup), np.diff(bounds))
    k, size = Q.shape
    qa = np.maximum(Q[:, :, None], Q[:, None, :]).ravel()  # row >= column: the stored half
    qb = np.minimum(Q[:, :, None], Q[:, None, :]).ravel()
    vals = np.full(qa.size, np.nan)
    qs = snode[qb]
    order = np.argsort(qs, kind="stable")
    qbound = np.searchsorted(qs[order], np.arange(nsup + 1))
    # the last supernode (in the backward sweep: the one of lowest index) that reads each
    # supernode's block of Z; after it the block is dropped
    last = np.arange(nsup)
    for s in range(nsup):
        R = sn.rows(s)[bounds[s + 1] - bounds[s]:]
        if R.size:
            read = np.unique(snode[R])
            last[read] = np.minimum(last[read], s)
    drop = np.argsort(last, kind="stable")
    dbound = np.searchsorted(last[drop], np.arange(nsup + 1))
    Z: dict[int, np.ndarray] = {}
    closed = True
    for s in range(nsup - 1, -1, -1):
        c0, w = int(bounds[s]), int(bounds[s + 1] - bounds[s])
        rows = sn.rows(s)
        Ls = sn.block(s)
        # L_JJ^-1 explicitly (LAPACK dtrtri): faster here than a triangular solve per supernode
        # (3.2 against 3.8 s banded at 200 x 25 models, 12.5 against 13.5 s with CHOLMOD at
        # 100 x 100) and as accurate on these factors (1e-12 in sd units)
        Linv, info = lapack.dtrtri(np.asfortranarray(Ls[:w]), lower=1)
        if info != 0:
            raise SingularError(f"selected inverse: singular diagonal block (info {info})")
        Linv = np.tril(Linv)
        Sinv = Linv.T @ Linv  # (L_JJ L_JJ^T)^-1
        R = rows[w:]
        r = R.size
        if r:
            Lbar = Ls[w:] @ Linv
            ZRR = np.empty((r, r))
            sr = snode[R]
            cut = np.flatnonzero(np.diff(sr)) + 1
            g0s, g1s = np.r_[0, cut], np.r_[cut, r]
            for g0, g1 in zip(g0s.tolist(), g1s.tolist()):
                t = int(sr[g0])
                rt, Zt = sn.rows(t), Z[t]
                pos = np.searchsorted(rt, R[g0:])
                if (pos >= rt.size).any() or (rt[np.minimum(pos, rt.size - 1)] != R[g0:]).any():
                    closed = False  # not the pattern of a Cholesky factor: no recurrence
                    break
                ZRR[g0:, g0:g1] = Zt[np.ix_(pos, R[g0:g1] - bounds[t])]
                ZRR[g0:g1, g1:] = ZRR[g1:, g0:g1].T
            if not closed:
                break
            ZRJ = -(ZRR @ Lbar)
            ZJJ = Sinv - Lbar.T @ ZRJ
            Zs = np.vstack([0.5 * (ZJJ + ZJJ.T), ZRJ])
        else:
            Zs = Sinv
        Z[s] = Zs
        sel = order[qbound[s]:qbound[s + 1]]
        if sel.size:
            pos = np.minimum(np.searchsorted(rows, qa[sel]), rows.size - 1)
            hit = rows[pos] == qa[sel]
            vals[sel[hit]] = Zs[pos[hit], qb[sel[hit]] - c0]
        for t in drop[dbound[s]:dbound[s + 1]].tolist():
            Z.pop(int(t), None)
    out = vals.reshape(k, size, size)
    if not closed:
        return out, np.zeros(k, dtype=bool)
    ok: np.ndarray = np.asarray(~np.isnan(out).any(axis=(1, 2)))
    return out, ok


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

    return Factor(o, diag, piv, solve, lower, cb.size, lambda: _band_supernodes(cb, p))


def _band_supernodes(cb: np.ndarray, perm: np.ndarray) -> _Supernodes:
    """The banded factor (LAPACK lower band storage ``cb``: L[i, j] = cb[i - j, j]) as dense
    supernodes of about a band's width: the columns j0 ... j1 - 1 with the rows j0 ...
    j1 - 1 + b, zeros outside the band (a closed pattern, so Takahashi's recurrences apply)."""
    b = cb.shape[0] - 1
    n = cb.shape[1]
    # panels of w columns: the products cost 2 n b^2 + 2 n b w flops, the gathers n b^2 / w
    w = max(32, b // _BAND_PANEL)
    bounds = np.r_[np.arange(0, n, w), n].astype(np.int64)

    def rows(s: int) -> np.ndarray:
        return np.arange(bounds[s], min(int(bounds[s + 1]) - 1 + b, n - 1) + 1)

    def block(s: int) -> np.ndarray:
        j0, j1 = int(bounds[s]), int(bounds[s + 1])
        m = min(j1 - 1 + b, n - 1) + 1 - j0
        i = np.arange(m)[:, None]
        c = np.arange(j1 - j0)[None, :]
        d = i - c  # L[j0 + i, j0 + c] = cb[i - c, j0 + c]
        inside = (d >= 0) & (d <= b)
        out = np.zeros((m, j1 - j0))
        out[inside] = cb[d[inside], (j0 + np.broadcast_to(c, d.shape))[inside]]
        return out

    return _Supernodes(bounds, rows, block, perm)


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


def _cholmod_options() -> Any:
    """cvxopt's CHOLMOD module with postcal's settings: a supernodal LL^T factor in the given
    order exactly (no other method tried, no postordering of it: AMD's order is postordered
    already, and the factor's P is then the ordering's, as the pivots and the selected inverse
    need; the same speed measured).  cvxopt keeps one set of options per process: set before
    every call."""
    from cvxopt import cholmod

    cholmod.options["supernodal"] = 2
    cholmod.options["nmethods"] = 1
    cholmod.options["postorder"] = False
    return cholmod


def _cholmod_analyse(N: sp.csc_matrix, bw: int) -> Ordering:
    """AMD order of N's pattern (cvxopt's AMD on the lower triangle) and the cvxopt matrix
    of the lower triangle that every factorisation of this pattern fills."""
    from cvxopt import amd, matrix, spmatrix

    n = N.shape[0]
    cols = np.repeat(np.arange(n, dtype=np.int64), np.diff(N.indptr))
    src = np.flatnonzero(N.indices >= cols)  # the lower triangle, in CSC order
    A = spmatrix(matrix(N.data[src]), matrix(N.indices[src].astype(np.int64)),
                 matrix(cols[src]), (n, n))
    perm = np.asarray(amd.order(A, "L"), dtype=np.int64).ravel() if n else np.zeros(0, np.int64)
    return Ordering(n, "cholmod", perm.astype(np.intp), bw, _pattern_key(N), name="AMD",
                    template=(A, src))


def _cholmod(N: sp.csc_matrix, o: Ordering, diag: np.ndarray) -> Factor:
    """CHOLMOD's supernodal N = P^T L L^T P in the ordering's (AMD) order, through cvxopt."""
    from cvxopt import matrix

    cholmod = _cholmod_options()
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
            _cholmod_options()
            state["F"] = numeric()
        return state["F"]

    def solve(B: np.ndarray) -> np.ndarray:
        F = factor()
        _cholmod_options()
        X = matrix(np.array(B, dtype=float, order="F").reshape(o.n, -1))
        cholmod.solve(F, X)
        return np.asarray(X).reshape(B.shape)

    def supernodes() -> _Supernodes:
        # cvxopt gives L only by converting the factor itself (it is left symbolic): the next
        # solve factorises again
        F = factor()
        _cholmod_options()
        L = cholmod.getfactor(F)
        state["F"] = None
        indptr, indices, data = (np.asarray(x).ravel() for x in L.CCS)
        del L
        return _csc_supernodes(indptr, indices, data, perm)

    return Factor(o, diag, piv, solve, supernodes=supernodes)


def _csc_supernodes(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray,
                    perm: np.ndarray) -> _Supernodes:
    """The supernodes of a lower triangular CSC factor (rows ascending, the diagonal first):
    runs of columns j, j + 1, ... whose patterns nest (column j + 1's is column j's without
    row j)."""
    n = indptr.size - 1
    cnt = np.diff(indptr)
    second = np.full(n, -1, dtype=np.int64)
    has = cnt > 1
    second[has] = indices[indptr[:-1][has] + 1]
    joins = (cnt[1:] == cnt[:-1] - 1) & (second[:-1] == np.arange(1, n))
    bounds = np.r_[0, np.flatnonzero(~joins) + 1, n].astype(np.int64)

    def rows(s: int) -> np.ndarray:
        c0 = int(bounds[s])
        out: np.ndarray = indices[indptr[c0]:indptr[c0 + 1]]
        return out

    def block(s: int) -> np.ndarray:
        c0, c1 = int(bounds[s]), int(bounds[s + 1])
        w, m = c1 - c0, int(cnt[c0])
        k = np.arange(w, dtype=np.int64)
        flat = np.zeros(w * m)  # column k of the block, rows k ... m - 1, column after column
        flat[concat_ranges(k * m + k, k * m + m)] = data[indptr[c0]:indptr[c1]]
        out: np.ndarray = flat.reshape(w, m).T
        return out

    return _Supernodes(bounds, rows, block, perm)
