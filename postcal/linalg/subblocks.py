"""The model system of a large block factorised in sub-blocks of strips, the interface last.

One CHOLMOD factor of 100,000 models with 12 unknowns each does not fit a workstation (9.8 GB
resident, 15 GB while the next one is made).  :func:`postcal.linalg.ordering.subblock_plan`
cuts the block into K runs of consecutive strips (or, on a block of few long strips, of
cross-sections) along the band order of its models; the models of each run coupled to the next
run form a separator, the rest of the run is the interior of a sub-block, coupled only to the
separators before and after it.  In the elimination order interior 1, ..., interior K, then the
separators, the Cholesky factor of N is

    L = [ L_1                 ]      N_k = [ N_II  N_IB ] (interior k and its separators)
        [      ...            ]            [ N_BI  N_BB ]
        [           L_K       ]
        [ L_B1 ...  L_BK  L_S ]      L_k L_k^T = N_II,  L_Bk = N_BI L_k^-T,

with L_S L_S^T = S = N_BB - sum_k L_Bk L_Bk^T, the Schur complement of the interiors on the
interface: block-tridiagonal in the separators.  Each sub-block k is factorised on its own by
CHOLMOD (AMD within the interior, its separators ordered last), so that the trailing block T_k
of its factor is its Schur contribution: L_Bk L_Bk^T = N_BB(k) - T_k T_k^T.  The sub-blocks are
independent of one another (the design of a distributed solver: each could be on its own
machine, only their Schur contributions are summed); the interface is then factorised densely by
blocks (LAPACK).

Solves are the two triangular sweeps of L: y_k = L_k^-1 b_k per sub-block, the interface
r = b_B - sum_k L_Bk y_k, x_B = S^-1 r, then x_k = L_k^-T (y_k - L_Bk^T x_B).  The pivots of the
rank check are those of L (interiors and interface).  The diagonal blocks of N^-1 are
Takahashi's recurrences on each sub-block's factor, started from the interface's own selected
inverse on its separators (``Z_BB``), which makes them the blocks of N^-1 itself, not of the
sub-block's inverse.

The factors of the interiors are held as dense panels (:class:`postcal.linalg.panels.Panels`),
taken from CHOLMOD (cvxopt's factor cannot be solved with after its L is read, and it cannot
give the trailing block otherwise).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.linalg import lapack

from .base import Factor
from .ordering import Ordering, SingularError, SubblockPlan, cholmod_options
from .panels import BlockTridiagonal, Panels
from .supernodes import takahashi

__all__ = ["KEEP_BYTES", "SubblockFactor", "factorize_subblocks"]


# The interiors' panels held in memory at most (bytes).  The sub-blocks beyond are solved by
# factorising their interior again (CHOLMOD on the interior alone: about 1 s for 5,000 models)
# at each sweep through them: a solve sweeps twice (less one), B^T N^-1 B once.  The factor of
# 100,000 models in sub-blocks is about 5 GB of panels (docs/validation.md section 7), the
# memory target of the whole solve 6 GB, of which N itself takes 1.5 GB and the factorisation of
# one sub-block 1 GB while it runs; at 2 GiB the benchmark's peak was 6.1 GB
KEEP_BYTES = 2**30


@dataclass(frozen=True)
class Piece:
    """One factorised sub-block: its unknowns (original numbering; the interior, then its
    boundary: ``plan.interface[lo:hi]``), the coupling N_BI of its boundary with its interior
    and the panels of its interior's columns of L (None: not held; its solves then factorise
    the interior again, :func:`_interior_solver`)."""

    unknowns: np.ndarray
    interior: int
    lo: int
    hi: int
    coupling: sp.csr_matrix
    panels: Panels | None


def _cholmod(N: sp.csc_matrix, loc: np.ndarray, k: int) -> Any:
    """CHOLMOD's numeric factor of N[loc, loc] in the order of ``loc`` (cvxopt)."""
    from cvxopt import matrix, spmatrix

    m = loc.size
    low = sp.tril(N[loc][:, loc], format="coo")
    C = spmatrix(matrix(low.data), matrix(low.row.astype(np.int64)),
                 matrix(low.col.astype(np.int64)), (m, m))
    del low
    cholmod = cholmod_options()
    F = cholmod.symbolic(C, p=matrix(np.arange(m, dtype=np.int64)))  # loc is the order
    try:
        cholmod.numeric(C, F)
    except ArithmeticError as exc:  # the column (local order) whose pivot is not > 0
        j = int(exc.args[0]) if exc.args and isinstance(exc.args[0], int) else -1
        bad = loc[[j]] if 0 <= j < m else None
        raise SingularError(f"not positive definite at unknown {bad[0] if bad is not None else '?'} "
                            f"(CHOLMOD, sub-block {k + 1})", bad) from None
    return F


def _factor_piece(N: sp.csc_matrix, plan: SubblockPlan, k: int,
                  room: float = np.inf) -> tuple[Piece, np.ndarray, np.ndarray]:
    """CHOLMOD's factor of sub-block k in its order (the interior, then its boundary): the
    piece (with the panels of its interior if they take at most ``room`` bytes), the pivots of
    its interior and the Schur contribution of its interior onto the boundary, T T^T - N_BB
    (T: the trailing block of the factor)."""
    lo, hi = plan.boundary(k)
    inner = plan.interiors[k]
    loc = np.concatenate([inner, plan.interface[lo:hi]])
    m, ni = loc.size, inner.size
    L = cholmod_options().getfactor(_cholmod(N, loc, k))  # cvxopt's factor is symbolic after it
    indptr, indices, data = (np.asarray(x).ravel() for x in L.CCS)
    del L
    pivots = data[indptr[:ni]] ** 2  # the diagonal comes first in each column
    # the panels take the interior's entries and the upper triangles of their diagonal blocks
    panels = Panels.from_csc(indptr, indices, data, ni) if 8.2 * indptr[ni] <= room else None
    nb = m - ni
    T = np.zeros((nb, nb))
    cols = np.repeat(np.arange(nb), np.diff(indptr[ni:]))
    T[indices[indptr[ni]:] - ni, cols] = data[indptr[ni]:]
    del indptr, indices, data
    delta = _outer(T)
    bnd = loc[ni:]
    delta -= N[bnd][:, bnd].toarray()
    coupling = sp.csr_matrix(N[bnd][:, inner])
    return Piece(loc, ni, lo, hi, coupling, panels), pivots, delta


def _outer(T: np.ndarray) -> np.ndarray:
    """T T^T of a lower triangular T, by LAPACK's dlauum (U U^T of an upper triangular U: a
    third of the work of a general product) on T with its rows and columns reversed."""
    if T.size == 0:
        empty: np.ndarray = np.zeros(T.shape)
        return empty
    U = np.asfortranarray(T[::-1, ::-1])  # upper triangular
    c, info = lapack.dlauum(U, lower=0, overwrite_c=1)
    if info:
        raise SingularError(f"dlauum failed (info {info})")
    full = np.triu(c) + np.triu(c, 1).T
    out: np.ndarray = full[::-1, ::-1].copy()
    return out


def _interior_solver(N: sp.csc_matrix, piece: Piece, k: int) -> Callable[[np.ndarray], np.ndarray]:
    """X -> N_II^-1 X for the interior of a sub-block whose panels are not held: CHOLMOD's
    factor of the interior alone (in its AMD order; a third of the work of the sub-block with
    its boundary, which the Schur contribution needs), solved by CHOLMOD."""
    from cvxopt import matrix

    F = _cholmod(N, piece.unknowns[:piece.interior], k)

    def solve(X: np.ndarray) -> np.ndarray:
        cholmod = cholmod_options()
        Y = matrix(np.asfortranarray(X, dtype=float))
        cholmod.solve(F, Y)
        return np.asarray(Y)

    return solve


def factorize_subblocks(N: sp.csc_matrix, o: Ordering, diag: np.ndarray,
                        keep: int = KEEP_BYTES) -> SubblockFactor:
    """Factorise ``N`` in the sub-blocks of ``o`` (:func:`postcal.linalg.ordering.subblock_plan`),
    holding the factors of the interiors up to ``keep`` bytes (:data:`KEEP_BYTES`).

    Raises
    ------
    SingularError
        When a sub-block or the interface is not positive definite (the unknown where it broke
        down, original numbering).
    """
    plan: SubblockPlan = o.template
    B, seps = plan.interface, plan.seps
    D = [N[B[a:b]][:, B[a:b]].toarray() for a, b in zip(seps[:-1], seps[1:])]
    E = [N[B[b:c]][:, B[a:b]].toarray() for a, b, c in zip(seps[:-2], seps[1:-1], seps[2:])]
    pieces = []
    piv = np.empty(o.n)
    held = 0
    for k in range(len(plan.interiors)):
        piece, pivots, delta = _factor_piece(N, plan, k, room=keep - held)
        piv[piece.unknowns[:piece.interior]] = pivots
        _add(D, E, seps, piece, delta)
        del delta
        if piece.panels is not None:
            held += piece.panels.nbytes
        pieces.append(piece)
    try:
        interface = BlockTridiagonal(D, E)
    except SingularError as exc:
        raise SingularError(str(exc), B[exc.unknowns]) from None
    piv[B] = interface.pivots()
    dropped = any(p.panels is None for p in pieces)
    return SubblockFactor(o, diag, piv, pieces, interface, N if dropped else None)


def _add(D: list[np.ndarray], E: list[np.ndarray], seps: np.ndarray, piece: Piece,
         delta: np.ndarray) -> None:
    """Add a sub-block's Schur contribution (on its separators lo ... hi of the interface) to
    the interface's blocks."""
    j0 = int(np.searchsorted(seps, piece.lo))  # its first separator
    at = seps[j0:] - piece.lo
    for i in range(len(D) - j0):
        a, b = int(at[i]), int(at[i + 1])
        if a >= delta.shape[0]:
            break
        D[j0 + i] += delta[a:b, a:b]
        if i and j0 + i - 1 < len(E):
            E[j0 + i - 1] += delta[a:b, int(at[i - 1]):a]


class SubblockFactor(Factor):
    """The factor of N in sub-blocks (see the module): the panels of each interior and the
    block-tridiagonal factor of the interface, with the interface of :class:`Factor`."""

    def __init__(self, o: Ordering, diag: np.ndarray, piv: np.ndarray, pieces: list[Piece],
                 interface: BlockTridiagonal, N: sp.csc_matrix | None = None) -> None:
        self.plan: SubblockPlan = o.template
        self.pieces = pieces
        self.interface = interface
        self._N = N  # for the sub-blocks whose factors are not held
        # the held ones first in a forward sweep, so that the last one made again is still
        # there for the backward sweep
        held = [k for k, p in enumerate(pieces) if p.panels is not None]
        self._order = held + [k for k, p in enumerate(pieces) if p.panels is None]
        entries = sum(p.panels.data.size for p in pieces if p.panels is not None)
        super().__init__(o, diag, piv, self._solve_all, entries=entries + interface.nbytes // 8)

    @property
    def nbytes(self) -> int:
        """Memory held by the factor (panels and interface), bytes."""
        held = sum(p.panels.nbytes for p in self.pieces if p.panels is not None)
        return held + self.interface.nbytes

    @property
    def held(self) -> int:
        """How many sub-blocks' factors are held (the others are made again at each sweep)."""
        return sum(p.panels is not None for p in self.pieces)

    def _panels(self, k: int) -> Panels:
        """The panels of sub-block k, made again if they are not held."""
        panels = self.pieces[k].panels
        if panels is None:
            assert self._N is not None
            panels = _factor_piece(self._N, self.plan, k)[0].panels
            assert panels is not None
        return panels

    def _solver(self, k: int) -> Callable[[np.ndarray], np.ndarray]:
        assert self._N is not None
        return _interior_solver(self._N, self.pieces[k], k)

    def _forward(self, B: np.ndarray) -> tuple[dict[int, np.ndarray], np.ndarray, Any]:
        """The forward sweep through the sub-blocks: r = b_B - sum_k N_BI N_II^-1 b_k and, per
        sub-block, y_k = L_k^-1 b_k (held) or u_k = N_II^-1 b_k (made again; y_k^T y_k =
        b_k^T u_k); also the solver of the last sub-block made again, (k, solver)."""
        r = np.array(B[self.plan.interface], dtype=float)
        out = {}
        last = None
        for k in self._order:
            p = self.pieces[k]
            b = B[p.unknowns[:p.interior]]
            if p.panels is not None:
                X = np.zeros((p.unknowns.size, B.shape[1]))
                X[:p.interior] = b
                p.panels.forward(X)
                out[k] = X[:p.interior]
                r[p.lo:p.hi] += X[p.interior:]  # -L_BI y_k
            else:
                last = (k, self._solver(k))
                out[k] = last[1](b)
                r[p.lo:p.hi] -= p.coupling @ out[k]
        return out, r, last

    def _solve_all(self, B: np.ndarray) -> np.ndarray:
        B2 = B.reshape(self.n, -1)
        ys, r, last = self._forward(B2)
        xb = self.interface.backward(self.interface.forward(r))
        X = np.empty(B2.shape)
        X[self.plan.interface] = xb
        for k in self._order[::-1]:
            p = self.pieces[k]
            inner = p.unknowns[:p.interior]
            if p.panels is not None:  # x_k = L_k^-T (y_k - L_Bk^T x_B)
                Xl = np.vstack([ys.pop(k), xb[p.lo:p.hi]])
                p.panels.backward(Xl)
                X[inner] = Xl[:p.interior]
            else:  # x_k = N_II^-1 (b_k - N_IB x_B)
                solve = last[1] if last is not None and last[0] == k else self._solver(k)
                last = None
                X[inner] = solve(B2[inner] - p.coupling.T @ xb[p.lo:p.hi])
        return X.reshape(B.shape)

    def quadratic(self, B: np.ndarray) -> np.ndarray:
        """B^T N^-1 B = sum_k y_k^T y_k + y_B^T y_B: the forward sweep only."""
        B = np.asarray(B, dtype=float)
        if B.ndim != 2 or B.shape[0] != self.n:
            raise ValueError(f"need a matrix of {self.n} rows, not shape {B.shape}")
        if B.size == 0:
            return np.zeros((B.shape[1], B.shape[1]))
        ys, r, _ = self._forward(B)
        yb = self.interface.forward(r)
        Q = yb.T @ yb
        for k, y in ys.items():
            p = self.pieces[k]
            Q += y.T @ y if p.panels is not None else B[p.unknowns[:p.interior]].T @ y
        out: np.ndarray = 0.5 * (Q + Q.T)
        return out

    def inverse_sets(self, U: np.ndarray) -> np.ndarray:
        """Blocks N^-1[U_i, U_i] for sets of unknowns U (k, size) (see
        :meth:`Factor.inverse_sets`): Takahashi's recurrences on the factor of the sub-block
        that holds a set (its interior and the separators of its boundary), started from the
        interface's selected inverse on those separators; sets in the interface (one separator
        or two neighbouring ones) from that inverse; any other set by solves."""
        U = np.asarray(U, dtype=np.int64)
        k, size = U.shape
        out = np.full((k, size, size), np.nan)
        if k == 0:
            return out
        K = len(self.pieces)
        owner = np.full(self.n, K, dtype=np.int64)  # K: the interface
        at = np.empty(self.n, dtype=np.int64)  # place in its interior / in the interface
        for j, p in enumerate(self.pieces):
            owner[p.unknowns[:p.interior]] = j
            at[p.unknowns[:p.interior]] = np.arange(p.interior)
        at[self.plan.interface] = np.arange(self.plan.interface.size)
        own, pos = owner[U], at[U]
        piece = np.where(own < K, own, -1).max(axis=1)  # the sub-block of a set's interior part
        alike = ((own == K) | (own == piece[:, None])).all(axis=1)
        Zd, Ze = self.interface.inverse()
        seps = self.plan.seps
        for j, p in enumerate(self.pieces):
            sel = np.flatnonzero(alike & (piece == j))
            if sel.size == 0:
                continue
            inside = own[sel] == j
            fits = (inside | ((pos[sel] >= p.lo) & (pos[sel] < p.hi))).all(axis=1)
            sel = sel[fits]
            if sel.size == 0:
                continue
            local = np.where(own[sel] == j, pos[sel], p.interior + pos[sel] - p.lo)
            panels = self._panels(j)
            seed = {}
            if p.hi > p.lo:
                seed[panels.bounds.size - 1] = _boundary_inverse(Zd, Ze, seps, p.lo, p.hi)
            got, ok = takahashi(panels.supernodes(p.unknowns), local, seed)
            out[sel[ok]] = got[ok]
        sel = np.flatnonzero((own == K).all(axis=1))
        if sel.size:
            out[sel] = _interface_sets(Zd, Ze, seps, pos[sel])
        todo = np.isnan(out).any(axis=(1, 2))
        if todo.any():
            out[todo] = self._inverse_by_solves(U[todo])
        sym: np.ndarray = 0.5 * (out + out.transpose(0, 2, 1))
        return sym


def _boundary_inverse(Zd: list[np.ndarray], Ze: list[np.ndarray], seps: np.ndarray, lo: int,
                      hi: int) -> np.ndarray:
    """The dense block of N^-1 on the interface positions lo ... hi - 1 (one separator or two
    neighbouring ones), from the interface's selected inverse."""
    j0 = int(np.searchsorted(seps, lo))
    j1 = int(np.searchsorted(seps, hi))  # separators j0 ... j1 - 1
    if j1 - j0 == 1:
        return Zd[j0]
    return np.block([[Zd[j0], Ze[j0].T], [Ze[j0], Zd[j0 + 1]]])


def _interface_sets(Zd: list[np.ndarray], Ze: list[np.ndarray], seps: np.ndarray,
                    Q: np.ndarray) -> np.ndarray:
    """Blocks Z[Q_i, Q_i] for sets of interface positions from the blocks of the interface's
    inverse: NaN for a set that spans more than two neighbouring separators."""
    k, size = Q.shape
    out = np.full((k, size, size), np.nan)
    j = np.searchsorted(seps, Q, side="right") - 1  # separator of each position
    j0 = j.min(axis=1)
    near = j.max(axis=1) - j0 <= 1
    for first in np.unique(j0[near]).tolist():
        sel = np.flatnonzero(near & (j0 == first))
        lo, hi = int(seps[first]), int(seps[min(first + 2, seps.size - 1)])
        Z = _boundary_inverse(Zd, Ze, seps, lo, hi)
        r = Q[sel] - lo
        out[sel] = Z[r[:, :, None], r[:, None, :]]
    return out
