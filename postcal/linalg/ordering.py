"""Symbolic analysis of the sparse model systems: the fill- or band-reducing order of the unknowns
and the choice of the factorisation method, cached per sparsity pattern.

The methods and the rule of ``"auto"`` are described in :mod:`postcal.linalg.sparse`, which
factorises in the orders made here.
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from ..threads import FACTOR_ENV, FACTOR_METHODS, factor_method

METHODS = FACTOR_METHODS


ENV = FACTOR_ENV  # overrides the method of "auto" (e.g. for benchmarks): postcal.threads


BAND_BYTES = 768 * 2**20  # banded storage above this: the band is too wide for "banded"


# "auto": banded while n (b + 1)^2 (its flops, n unknowns, band b) stays under this, else
# CHOLMOD where installed.  Measured on the real reduced systems (bench/bench_factor.py, cpu s,
# 12 unknowns per model): 200 x 25 models (n b^2 = 6.3e9) banded 0.64 s against CHOLMOD 1.28 s;
# 50 x 100 (2.4e10) banded 1.6-1.8 s against 1.2 s; 100 x 100 (6.9e11) CHOLMOD 3.2-4.6 s
BAND_WORK = 1.2e10


_CACHE_SIZE = 8


log = logging.getLogger("postcal")


_said: set[str] = set()  # the solver lines already logged by this process (each said once)


EDGE_CM_BAND = 2**20  # band entries of RCM above which the edge-rooted order is tried too


# "auto": above this many unknowns one CHOLMOD factor of the whole model system does not fit the
# memory target of a factor (2-3 GB: the whole solve of 100,000 models is to stay within 6 GB,
# with N itself 1.5 GB), and the system is factorised in sub-blocks (postcal.linalg.subblocks).
# Measured on the real reduced systems (12 unknowns per model, AMD, cvxopt 1.3.3, resident
# memory above N): 20,000 models (240,000 unknowns) 1.55 GB with the factor, 2.0 GB while it is
# made, 7.5 s; 30,000 models (360,000) 2.24 GB and 2.87 GB, 14.8 s; 100,000 models 9.8 GB.
# Sub-blocks cost about twice CHOLMOD's time (16.7 s at 20,000 models), so only where needed
SUBBLOCKS_ABOVE = 360_000


# unknowns per sub-block: the size of one CHOLMOD factorisation of an interior.  Its factor
# costs about 3,900 entries of L per model (31 kB) at 5,000 models against 4,800 at 10,000
# and 6,000 at 20,000, and it takes 0.7 s against 2.0 and 7.5 s (cpu): smaller pieces cost
# less per model, while each one adds a separator of about one strip to the interface
SUBBLOCK_UNKNOWNS = 60_000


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


def pattern_key(N: sp.csc_matrix) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    h.update(np.asarray(N.shape, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(N.indptr).tobytes())
    h.update(np.ascontiguousarray(N.indices).tobytes())
    return h.digest()


def bandwidth(N: sp.spmatrix, perm: np.ndarray) -> int:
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


def as_csc(N: Any) -> sp.csc_matrix:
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
    method : {"auto", "banded", "superlu", "cholmod", "subblocks"}
        "auto": banded Cholesky if the band of the band-reducing order fits in
        :data:`BAND_BYTES` and its work n (b + 1)^2 in :data:`BAND_WORK`, else CHOLMOD if cvxopt
        is installed (sub-blocks, :func:`subblock_plan`, above :data:`SUBBLOCKS_ABOVE` unknowns
        when ``groups`` are given), else SuperLU; ``$POSTCAL_FACTOR`` overrides "auto".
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
    N = as_csc(N)
    n = N.shape[0]
    if method == "auto":
        method = factor_method()  # $POSTCAL_FACTOR, checked (InputError naming it); unset: auto
        if method in ("cholmod", "subblocks") and not cholmod_available():
            raise InputError(f"${ENV} is {method!r}, but cvxopt's CHOLMOD does not load (a broken "
                             f"install?); reinstall cvxopt, or unset ${ENV}")
    if method in ("cholmod", "subblocks") and not cholmod_available():
        raise ImportError(f"method {method!r} needs the cvxopt package (pip install cvxopt; in a clone "
                          "pip install -e '.[cholmod]')")
    perm, bw = None, -1
    name = ""
    if method in ("auto", "banded"):  # "subblocks" orders in subblock_plan
        if groups is not None and n:
            perm = _grouped_order(N, np.asarray(groups))
            bw = bandwidth(N, perm)
            name = "Cuthill-McKee on the graph of the models"
        else:
            perm, bw = _band_order(N, lambda bw: n * (bw + 1) > EDGE_CM_BAND)
            name = "Cuthill-McKee"
        if method == "auto":
            narrow = 8 * n * (bw + 1) <= BAND_BYTES and n * (bw + 1) ** 2 <= BAND_WORK
            method = "banded" if narrow else "cholmod" if cholmod_available() else "superlu"
            if method == "cholmod" and n > SUBBLOCKS_ABOVE and groups is not None:
                method = "subblocks"
            if method == "superlu":
                say_once("superlu", logging.WARNING,
                          f"postcal: a model system of {n:,} unknowns with a wide band (b = {bw:,}) "
                          "is factorised with SuperLU; CHOLMOD is several times faster and needs half "
                          "the memory: install cvxopt (pip install cvxopt; in a clone pip install -e '.[cholmod]')")
    if method == "banded":
        assert perm is not None
        return Ordering(n, method, perm, bw, pattern_key(N), band_scatter(N, perm, bw), name)
    if method == "cholmod":
        return _cholmod_analyse(N, bw)
    if method == "subblocks":
        return subblock_plan(N, np.arange(n) if groups is None else np.asarray(groups))
    # superlu: its MMD order comes from the first factorisation (scipy does not expose the
    # ordering alone), which factorize() keeps for the next ones
    return Ordering(n, method, None, bw, pattern_key(N), name="MMD on A^T + A (SuperLU)")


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


def say_once(key: str, level: int, message: str) -> None:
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
    bw = bandwidth(N, perm) if N.shape[0] else 0
    edge = _edge_rooted_cm(N) if try_edge(bw) else None
    if edge is not None:
        bw_edge = bandwidth(N, edge)
        if bw_edge < bw:
            perm, bw = edge, bw_edge
    return perm, bw


def _group_graph(N: sp.csc_matrix, groups: np.ndarray) -> tuple[np.ndarray, sp.csc_matrix]:
    """The group of each unknown (0 ... G - 1) and the quotient graph of ``groups`` (G, G): two
    groups adjacent where any of their unknowns are."""
    n = N.shape[0]
    if groups.shape != (n,):
        raise ValueError(f"groups must have one entry per unknown ({n}), not shape {groups.shape}")
    _, g = np.unique(groups, return_inverse=True)
    n_g = int(g.max()) + 1
    member = sp.csr_matrix((np.ones(n), (np.arange(n), g)), shape=(n, n_g))
    pattern = sp.csc_matrix((np.ones(N.indices.size), N.indices, N.indptr), shape=N.shape)
    return g, as_csc(member.T @ pattern @ member)


def _grouped_order(N: sp.csc_matrix, groups: np.ndarray) -> np.ndarray:
    """The band order of the quotient graph of ``groups``, expanded to the unknowns: each
    group's together, in their order."""
    n = N.shape[0]
    g, Q = _group_graph(N, groups)
    n_g = Q.shape[0]
    qperm, _ = _band_order(Q, lambda bw: True)  # a few thousand nodes: both orders are cheap
    rank = np.empty(n_g, dtype=np.int64)
    rank[qperm] = np.arange(n_g)
    perm: np.ndarray = np.lexsort((np.arange(n), rank[g])).astype(np.intp)
    return perm


def band_scatter(N: sp.csc_matrix, perm: np.ndarray, bw: int) -> tuple[np.ndarray, np.ndarray]:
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
    key = pattern_key(N) + method.encode()
    if groups is not None:
        key += hashlib.blake2b(np.ascontiguousarray(groups, dtype=np.int64).tobytes(),
                               digest_size=16).digest()
    return key


def remember(N: sp.csc_matrix, method: str, groups: np.ndarray | None, ordering: Ordering) -> None:
    """Keep ``ordering`` (SuperLU's own, known after its first factorisation) for N's pattern."""
    _orderings[_cache_key(N, method, groups)] = ordering


def ordering_for(N: sp.csc_matrix, method: str, groups: np.ndarray | None = None) -> Ordering:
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


def cholmod_options() -> Any:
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
    return Ordering(n, "cholmod", perm.astype(np.intp), bw, pattern_key(N), name="AMD",
                    template=(A, src))


@dataclass(frozen=True)
class SubblockPlan:
    """The partition of :func:`subblock_plan`: the interior unknowns of each sub-block (in its
    elimination order) and the interface, separator after separator.

    Separator j (the models of sub-block j coupled to sub-block j + 1) is ``interface[
    seps[j]:seps[j + 1]]``; sub-block k's boundary is separators k - 1 and k (those that
    exist), so the interface system is block-tridiagonal in the separators.
    """

    interiors: tuple[np.ndarray, ...]
    interface: np.ndarray
    seps: np.ndarray  # (K,) bounds of the K - 1 separators in ``interface``

    def boundary(self, k: int) -> tuple[int, int]:
        """Positions in ``interface`` of sub-block k's boundary (its separators k - 1 and k)."""
        K = len(self.interiors)
        return int(self.seps[max(k - 1, 0)]), int(self.seps[min(k + 1, K - 1)])


def subblock_plan(N: sp.csc_matrix, groups: np.ndarray,
                  unknowns: int = SUBBLOCK_UNKNOWNS) -> Ordering:
    """Sub-blocks of consecutive strips, with the interface between them ordered last.

    The graph of the groups (models) is put in its band order (Cuthill-McKee, rooted at the
    far edge: level after level across the short side of the block, i.e. strip after strip
    on a block of many short strips and cross-section after cross-section on one of few long
    strips) and cut into K runs of at least the band's width and about ``unknowns`` unknowns.
    Separator j is the set of models of run j coupled to a later run; the rest of run j is
    the interior of sub-block j, coupled only to separators j - 1 and j (a run is wider than
    the band).  Each interior is ordered by AMD on its graph of models, each model's unknowns
    kept together; the elimination order is every interior, then the separators in turn.
    """
    from cvxopt import amd, matrix, spmatrix

    n = N.shape[0]
    g, Q = _group_graph(N, groups)
    G = Q.shape[0]
    qperm, bw = _band_order(Q, lambda bw: True)
    rank = np.empty(G, dtype=np.int64)
    rank[qperm] = np.arange(G)
    cnt = np.bincount(g, minlength=G)
    size = max(bw + 1, int(unknowns * G / max(n, 1)))  # groups per run
    K = max(1, G // size)
    part = rank * K // G  # consecutive runs of the band order, each at least `size` long
    Qc = Q.tocoo()
    if np.abs(part[Qc.row] - part[Qc.col]).max(initial=0) > 1:  # cannot happen: runs > band
        raise AssertionError("sub-blocks coupled beyond their neighbours")
    sep = np.zeros(G, dtype=bool)
    sep[Qc.row[part[Qc.col] > part[Qc.row]]] = True
    key = np.empty(G, dtype=np.int64)
    placed = 0
    for k in range(K):
        inner = qperm[(part[qperm] == k) & ~sep[qperm]]  # in the band order
        if inner.size > 1:
            A = sp.tril(Q[inner][:, inner]).tocoo()
            A = spmatrix(matrix(np.ones(A.nnz)), matrix(A.row.astype(np.int64)),
                         matrix(A.col.astype(np.int64)), (inner.size, inner.size))
            inner = inner[np.asarray(amd.order(A, "L"), dtype=np.int64).ravel()]
        key[inner] = placed + np.arange(inner.size)
        placed += inner.size
    seps = qperm[sep[qperm]]  # by run, each in the band order
    key[seps] = placed + np.arange(seps.size)
    perm = np.lexsort((np.arange(n), key[g])).astype(np.intp)
    inner_cnt = np.bincount(part[~sep], weights=cnt[~sep], minlength=K).astype(np.int64)
    sep_cnt = np.bincount(part[sep], weights=cnt[sep], minlength=K).astype(np.int64)[:K - 1]
    cut = np.r_[0, np.cumsum(inner_cnt)]
    n_in = int(cut[-1])
    plan = SubblockPlan(tuple(perm[cut[k]:cut[k + 1]] for k in range(K)), perm[n_in:],
                        np.r_[0, np.cumsum(sep_cnt)].astype(np.int64))
    name = (f"{K} sub-blocks of consecutive strips (Cuthill-McKee on the graph of the models), "
            f"AMD in each, the {K - 1} separators between them last")
    return Ordering(n, "subblocks", perm, bw, pattern_key(N), name=name, template=plan)
