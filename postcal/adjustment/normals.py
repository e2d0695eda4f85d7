"""The reduced normal equations of the independent-model adjustment and their factorisation
(docs/method.md section 6).

The whitened blocks of every row (:func:`whitened_design` as one sparse matrix), the normal
equations formed at a state with the points eliminated first (Schur complement) and the models
next (:func:`reduce`, block by block or from the sparse design), the model system factorised by
:mod:`postcal.linalg.sparse` (:class:`Reduced`, whose :attr:`Reduced.normals` are the K x K
normal equations of the deformation parameters), and the back-substitution of the increments.
The observations and the state are :mod:`postcal.adjustment.adjust`'s.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from ..core.block import plural
from ..errors import SingularModels
from ..linalg.factors import record_factorisation
from ..linalg.ordering import SingularError, concat_ranges
from ..linalg.sparse import Factor, factorize
from ..stats.normals import Normals
from .adjust import Observations, State
from .hinges import HeldFactor, Hinge, hold_for


@dataclass(frozen=True)
class GroupSums:
    """The u block, right-hand side, l^T P l (points eliminated) and observations less
    unknowns of every strip of a "strips" datum, and the strip of every model."""

    model_group: np.ndarray  # (M,)
    N_uu: np.ndarray  # (S, K, K)
    b_u: np.ndarray  # (S, K)
    lPl0: np.ndarray  # (S,)
    n_obs: np.ndarray  # (S,)


@dataclass(frozen=True)
class Reduced:
    """Normal equations after eliminating points and models: those of u, and the back-substitution."""

    lu: Factor  # the factorisation of the model system
    N_mu: np.ndarray  # (free model unknowns, k) coupling of models and u
    b_m: np.ndarray  # (free model unknowns,) reduced right-hand side of the models
    N_ap: sp.csr_matrix  # coupling of (models, u) with points
    b_p: np.ndarray  # (3P,) point right-hand side
    d_inv: np.ndarray  # (P, 3, 3) inverse point blocks of the normal matrix
    free: np.ndarray  # indices of the model unknowns that are not fixed by the datum
    # the u block and l^T P l with the points eliminated (the models not yet), observations
    # less the unknowns: what ``normals`` is made of
    N_uu: np.ndarray
    b_u: np.ndarray
    lPl0: float
    n_obs: int
    groups: GroupSums | None = None  # datum "strips": the same, strip by strip

    @property
    def one_pass(self) -> bool:
        """Whether every pass over the factor is dear (the sub-blocks re-make the factors they
        do not keep at each pass): then the step and the normals share one solve of all the
        columns, :attr:`solutions`."""
        return self.lu.info.method == "subblocks"

    @cached_property
    def solutions(self) -> np.ndarray:
        """N_mm^-1 [N_mu b_m] (free, K + 1), in one pass over the factor."""
        out: np.ndarray = self.lu.solve(np.column_stack([self.N_mu, self.b_m]))
        return out

    def group_normals(self) -> list[Normals]:
        """Datum "strips": the normal equations of u of every strip (its K parameters), the
        models eliminated, from one solve of K + 1 columns for all strips (the model system is
        block-diagonal by strip, so the columns of all strips share one right-hand side)."""
        g = self.groups
        assert g is not None, "group normals need the datum 'strips'"
        K = self.N_mu.shape[1]
        Y = self.solutions
        nm = self.N_ap.shape[0] // g.model_group.size if K == 0 else \
            (self.N_ap.shape[0] - K) // g.model_group.size
        row_group = g.model_group[self.free // nm]
        S = g.N_uu.shape[0]
        by = sp.csr_matrix((np.ones(row_group.size), (row_group, np.arange(row_group.size))),
                           shape=(S, row_group.size))
        # per strip: sum over its rows of N_mu^T Y and b_m^T y
        NY = np.asarray(by @ (self.N_mu[:, :, None] * Y[:, None, :]).reshape(row_group.size, -1))
        NY = NY.reshape(S, K, K + 1)
        bY = np.asarray(by @ (self.b_m * Y[:, K]))
        out = []
        for i in range(S):
            N_u = g.N_uu[i] - NY[i, :, :K]
            out.append(Normals(0.5 * (N_u + N_u.T), g.b_u[i] - NY[i, :, K],
                               float(g.lPl0[i] - bY[i]), int(g.n_obs[i])))
        return out

    @cached_property
    def normals(self) -> Normals:
        """Normal equations of u (K or K x groups columns), the models eliminated.

        Made when first asked for: a Gauss-Newton step uses only the back-substitution, and
        the elimination of the models from the u columns (a triangular solve per column) is
        needed at the last step alone."""
        n_u = self.N_uu.shape[0]
        B = np.column_stack([self.N_mu, self.b_m])
        if self.one_pass:  # the solutions made for the step serve
            Q = B.T @ self.solutions
            Q = 0.5 * (Q + Q.T)
        else:
            # [N_mu b_m]^T N_mm^-1 [N_mu b_m] in one go (one triangular solve per column, banded)
            Q = self.lu.quadratic(B)
        N_u = self.N_uu - Q[:n_u, :n_u]
        return Normals(0.5 * (N_u + N_u.T), self.b_u - Q[:n_u, n_u],
                       self.lPl0 - float(Q[n_u, n_u]), self.n_obs)


@dataclass(frozen=True)
class _Rows:
    """The whitened blocks of every row of a design at a state (u = 0)."""

    Wh: np.ndarray  # (n, 3, 3) whitening of each row (the point columns are -Wh)
    Am: np.ndarray  # (n, 3, nm) model columns (similarity, RO error)
    Au: np.ndarray | None  # (n, 3, K) deformation columns
    r: np.ndarray  # (n, 3) residuals
    Wz: np.ndarray | None  # (M, 5, 5) prior equations of the RO errors, Wz^T Wz = ro_W
    rz: np.ndarray | None  # (M, 5) their residuals


def _row_blocks(obs: Observations, state: State, G: np.ndarray | None) -> _Rows:
    """Each row's three equations whitened by the 3 x 3 factor of its covariance; with image
    noise each model has 12 unknowns (similarity, RO error) and 5 prior equations of its RO
    error."""
    n = obs.model.size
    nm = obs.n_model_unknowns
    Wh = obs.whitening()  # (n, 3, 3)
    y = state.observed(obs)
    g = state.s[obs.model, None] * np.einsum("nij,nj->ni", state.Q[obs.model], y - state.c[obs.model])
    zero, one = np.zeros(n), np.ones(n)
    gx, gy, gz = g.T
    # d(pred)/d(dt, dw, dl): [I, -[g]x, g]
    Am = np.stack([
        np.stack([one, zero, zero, zero, gz, -gy, gx], axis=1),
        np.stack([zero, one, zero, -gz, zero, gx, gy], axis=1),
        np.stack([zero, zero, one, gy, -gx, zero, gz], axis=1)], axis=1)
    if nm == 12:  # d(pred)/d(z) = -s Q L
        Az = -state.s[obs.model, None, None] * (state.Q[obs.model] @ obs.ro_L)
        Am = np.concatenate([Am, Az], axis=2)
    Am = Wh @ Am
    Au = None
    if G is not None:
        Au = Wh @ (-state.s[obs.model, None, None] * np.einsum("nij,njk->nik", state.Q[obs.model], G))
    r = np.einsum("nij,nj->ni", Wh, state.place(obs, y) - state.X[obs.point])
    Wz = rz = None
    if nm == 12:  # prior equations of the RO errors: Wz z = 0 + v, Wz^T Wz = ro_W
        assert obs.ro_W is not None and state.z is not None
        Wz = np.linalg.cholesky(obs.ro_W).transpose(0, 2, 1)  # (M, 5, 5)
        rz = np.einsum("kij,kj->ki", Wz, state.z)
    return _Rows(Wh, Am, Au, r, Wz, rz)


def whitened_design(obs: Observations, state: State, G: np.ndarray | None, group: np.ndarray | None,
            n_groups: int) -> tuple[sp.csr_matrix, np.ndarray, int]:
    """Whitened design [models | u | points] and residuals at ``state`` (u = 0): the blocks of
    :func:`_row_blocks` as one sparse matrix, the RO priors appended after the rows."""
    n, M, P = obs.model.size, obs.n_models, obs.point_ids.size
    nm = obs.n_model_unknowns
    b = _row_blocks(obs, state, G)
    eq = (3 * np.arange(n)[:, None] + np.arange(3)).ravel()  # (3n,)
    rows = [np.repeat(eq, nm)]
    cols = [(nm * obs.model[:, None, None] + np.arange(nm)[None, None, :]).repeat(3, axis=1).ravel()]
    data = [b.Am.ravel()]
    K = 0 if G is None else G.shape[2]
    if b.Au is not None:
        rows.append(np.repeat(eq, K))
        assert group is not None
        cols.append((nm * M + K * group[:, None, None] + np.arange(K)[None, None, :])
                    .repeat(3, axis=1).ravel())
        data.append(b.Au.ravel())
    n_u = K * n_groups
    rows.append(np.repeat(eq, 3))
    cols.append(nm * M + n_u + (3 * obs.point[:, None, None] + np.arange(3)[None, None, :])
                .repeat(3, axis=1).ravel())
    data.append((-b.Wh).ravel())
    r = b.r.ravel()
    n_rows = 3 * n
    if b.Wz is not None and b.rz is not None:
        peq = 3 * n + (5 * np.arange(M)[:, None] + np.arange(5)).ravel()
        rows.append(np.repeat(peq, 5))
        cols.append((nm * np.arange(M)[:, None, None] + 7 + np.arange(5)[None, None, :])
                    .repeat(5, axis=1).ravel())
        data.append(b.Wz.ravel())
        r = np.concatenate([r, b.rz.ravel()])
        n_rows += 5 * M
    A = sp.csr_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n_rows, nm * M + n_u + 3 * P))
    return A, r, n_u


def _point_blocks(N: sp.csr_matrix, na: int, P: int, ctrl_w: np.ndarray) -> np.ndarray:
    """(P, 3, 3) normal-matrix blocks of the points (control weights added)."""
    D = N[na:, na:].tocoo()
    blocks = np.zeros((P, 3, 3))
    same = D.row // 3 == D.col // 3
    np.add.at(blocks, (D.row[same] // 3, D.row[same] % 3, D.col[same] % 3), D.data[same])
    blocks[:, [0, 1, 2], [0, 1, 2]] += ctrl_w
    return blocks


def _block_diag(blocks: np.ndarray) -> sp.csr_matrix:
    """Sparse block-diagonal matrix of (P, 3, 3) blocks."""
    P = blocks.shape[0]
    return sp.bsr_matrix((blocks, np.arange(P), np.arange(P + 1)), shape=(3 * P, 3 * P)).tocsr()


def reduce(obs: Observations, state: State, G: np.ndarray | None = None,
           group: np.ndarray | None = None, n_groups: int = 1,
           hinges: list[Hinge] | None = None, factor: Factor | None = None) -> Reduced:
    """Form the normal equations at ``state`` and eliminate the points, then the models.

    ``G`` (n, 3, K) is the ground Jacobian of the deformation of every row of ``obs`` and
    ``group`` (n,) the parameter group of each row (e.g. its strip), giving K x n_groups columns.
    With one group the normal equations are formed block by block (:func:`_reduce_blocks`),
    else from the sparse design (:func:`_reduce_assembled`); both give the same system.
    ``hinges`` (:func:`postcal.adjustment.hinges.find_hinges`, found once per adjustment) are
    held by their roll in the model system.  With ``factor`` (that of an earlier state of the
    same adjustment) the model system is neither formed nor factorised: the right-hand sides
    and couplings at ``state`` with that factor, for a simplified Newton step.
    """
    if n_groups == 1:
        return _reduce_blocks(obs, state, G, hinges or [], factor)
    return _reduce_assembled(obs, state, G, group, n_groups, hinges or [], factor)


def _reduce_assembled(obs: Observations, state: State, G: np.ndarray | None = None,
                      group: np.ndarray | None = None, n_groups: int = 1,
                      hinges: list[Hinge] | None = None, factor: Factor | None = None) -> Reduced:
    """:func:`reduce` through the sparse design A: N = A^T A, points eliminated by sparse
    products."""
    A, r, n_u = whitened_design(obs, state, G, group if group is not None else np.zeros(obs.model.size,
                                                                                 dtype=int), n_groups)
    M, P, nm = obs.n_models, obs.point_ids.size, obs.n_model_unknowns
    na = nm * M + n_u
    N = (A.T @ A).tocsr()
    b = -(A.T @ r)
    dX = (state.X - np.nan_to_num(obs.ctrl_xyz)).ravel()  # control residuals X - X_ref
    wc = obs.ctrl_w.ravel()
    d_inv = np.linalg.inv(_point_blocks(N, na, P, obs.ctrl_w))  # (P, 3, 3)
    b_p = b[na:] - wc * dX
    N_ap = N[:na, na:]
    D_inv = _block_diag(d_inv)
    N_red = (N[:na, :na] - N_ap @ D_inv @ N_ap.T).tocsc()
    Db = D_inv @ b_p
    b_red = b[:na] - N_ap @ Db
    fixed = 0 if obs.datum == "control" else 7  # the free datum holds the first model's similarity
    N_mm = N_red[fixed:nm * M, fixed:nm * M]  # a slice: free is a range (fancy indexing costs)
    N_mu = N_red[fixed:nm * M, nm * M:].toarray() if n_u else np.zeros((nm * M - fixed, 0))
    N_uu = N_red[nm * M:, nm * M:].toarray()
    lPl0 = float(r @ r + (wc * dX * dX).sum() - b_p @ Db)
    return _eliminate_models(obs, N_mm, N_mu, N_uu, b_red[fixed:nm * M], b_red[nm * M:], lPl0,
                             r.size + int((wc > 0).sum()) - 3 * P, N_ap, b_p, d_inv, hinges or [],
                             factor)


def _eliminate_models(obs: Observations, N_mm: sp.spmatrix, N_mu: np.ndarray, N_uu: np.ndarray,
                      b_m: np.ndarray, b_u: np.ndarray, lPl0: float, n_obs0: int,
                      N_ap: sp.csr_matrix, b_p: np.ndarray, d_inv: np.ndarray,
                      hinges: list[Hinge], factor: Factor | None = None,
                      groups: GroupSums | None = None) -> Reduced:
    """Factorise the model system (free unknowns, the hinges held) and eliminate it from the u
    columns.

    ``lPl0``: l^T P l less the points' share; ``n_obs0``: observations less the point unknowns.
    """
    M, nm = obs.n_models, obs.n_model_unknowns
    # the free datum holds the first model's similarity ("strips": a held model per strip)
    fixed = 0 if obs.datum in ("control", "strips") else 7
    free = np.arange(fixed, nm * M)
    hold = hold_for(obs, hinges, fixed)
    if factor is not None:  # a simplified Newton step: the factor of an earlier state
        return Reduced(factor, N_mu, b_m, N_ap, b_p, d_inv, free, N_uu, b_u, lPl0,
                       n_obs0 - free.size + (hold.count if hold is not None else 0), groups)
    if hold is not None:
        N_mm = hold.system(N_mm)
    try:
        # N_mm is symmetric positive definite once the datum is fixed: a sparse Cholesky in a
        # fill-reducing order, reused over the iterations (postcal.linalg.sparse; make bench times it)
        # ordered model by model (the unknowns of a model share their couplings)
        lu = factorize(N_mm, groups=free // nm)
        record_factorisation(lu)
    except SingularError as exc:  # not positive definite
        models = sorted(set((free[exc.unknowns] // nm).tolist())) if exc.unknowns.size else []
        raise SingularModels(f"the block adjustment is singular ({exc}): a model is not tied "
                             "to the rest, or the control does not fix the datum",
                             tuple(models)) from None
    _check_rank(lu, N_mm.diagonal(), free, nm)
    held = 0
    if hold is not None:
        lu = HeldFactor(lu, hold)
        held = hold.count  # each held roll is a datum condition: one observation more
    return Reduced(lu, N_mu, b_m, N_ap, b_p, d_inv, free, N_uu, b_u, lPl0,
                   n_obs0 - free.size + held, groups)


def _summing(index: np.ndarray, size: int) -> sp.csr_matrix:
    """The 0/1 matrix (size, n) that sums rows with the same ``index``: S @ values is the sum
    by index in C (np.add.at and np.add.reduceat are slow on many short segments)."""
    return sp.csr_matrix((np.ones(index.size), (index, np.arange(index.size))),
                         shape=(size, index.size))


def _sum_by(S: sp.csr_matrix, values: np.ndarray) -> np.ndarray:
    """Sum of ``values`` (n, ...) by the index of the summing matrix ``S``: (size, ...)."""
    out: np.ndarray = np.asarray(S @ values.reshape(values.shape[0], -1))
    return out.reshape((S.shape[0],) + values.shape[1:])


@dataclass(frozen=True)
class _Pairs:
    """The pairs of rows (i, j) of one point, both orders and each row with itself: where the
    elimination of the points couples models k_i and k_j.  Sorted by the model block (k_i, k_j)
    they fill, block rows in order."""

    i: np.ndarray  # (q,) rows
    j: np.ndarray  # (q,)
    starts: np.ndarray  # (b,) first pair of each block
    block_col: np.ndarray  # (b,) k_j of each block
    indptr: np.ndarray  # (M + 1,) blocks of each block row k_i
    diag: np.ndarray  # (M,) the block (k, k) of each model
    by_model: sp.csr_matrix  # (M, n) sums rows by model
    by_point: sp.csr_matrix  # (P, n) sums rows by point
    # CSR pattern of N_ap by (nm, K): order of the entries, column indices, row pointers
    coupling: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = \
        field(default_factory=dict)
    # the same of the model system by (nm, fixed): where its entries are in the blocks
    system: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = \
        field(default_factory=dict)


_pairs_cache: OrderedDict[bytes, _Pairs] = OrderedDict()


def _pairs(obs: Observations) -> _Pairs:
    """The row pairs of ``obs`` (cached by its model and point numbering: the Gauss-Newton
    iterations share them)."""
    M, P = obs.n_models, obs.point_ids.size
    h = hashlib.blake2b(digest_size=16)
    for a in (np.asarray([M, P]), obs.model, obs.point):
        h.update(np.ascontiguousarray(a, dtype=np.int64).tobytes())
    key = h.digest()
    got = _pairs_cache.get(key)
    if got is not None:
        _pairs_cache.move_to_end(key)
        return got
    model, point = obs.model.astype(np.int64), obs.point.astype(np.int64)
    order = np.argsort(point, kind="stable")
    ps = point[order]
    cnt = np.bincount(point, minlength=P)
    first = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    i = np.repeat(order, cnt[ps])
    j = order[concat_ranges(first[ps], first[ps] + cnt[ps])]
    bkey = model[i] * M + model[j]
    srt = np.argsort(bkey, kind="stable")
    i, j, bkey = i[srt], j[srt], bkey[srt]
    starts = np.flatnonzero(np.r_[True, bkey[1:] != bkey[:-1]])
    ukey = bkey[starts]
    brow = ukey // M
    got = _Pairs(i, j, starts, ukey % M, np.searchsorted(brow, np.arange(M + 1)),
                 np.searchsorted(ukey, np.arange(M) * (M + 1)), _summing(model, M),
                 _summing(point, P))
    _pairs_cache[key] = got
    while len(_pairs_cache) > 4:
        _pairs_cache.popitem(last=False)
    return got


def _coupling(obs: Observations, pr: _Pairs, E: np.ndarray, Eu: np.ndarray) -> sp.csr_matrix:
    """N_ap (nm M + K, 3P), the coupling of (models, u) with the points, for the
    back-substitution: the model-point blocks E (n, nm, 3) of every row and the u-point blocks
    Eu (P, K, 3).  Its CSR pattern is fixed by the numbering (kept with the pairs)."""
    n, M, P, nm = obs.model.size, obs.n_models, obs.point_ids.size, obs.n_model_unknowns
    K = Eu.shape[1]
    shape = (nm * M + K, 3 * P)
    data = np.concatenate([E.ravel(), Eu.ravel()])
    cached = pr.coupling.get((nm, K))
    if cached is None:
        k, p = obs.model, obs.point
        rows_m = (nm * k[:, None, None] + np.arange(nm)[None, :, None]).repeat(3, axis=2)
        cols_m = (3 * p[:, None, None] + np.arange(3)[None, None, :]).repeat(nm, axis=1)
        rows_u = np.broadcast_to(nm * M + np.arange(K)[None, :, None], (P, K, 3))
        cols_u = np.broadcast_to(3 * np.arange(P)[:, None, None] + np.arange(3), (P, K, 3))
        rows = np.concatenate([rows_m.ravel(), rows_u.ravel()])
        cols = np.concatenate([cols_m.ravel(), cols_u.ravel()])
        # where each entry goes: the CSR of the entries' own numbers (exact in float64)
        where = sp.csr_matrix((np.arange(data.size, dtype=float), (rows, cols)), shape=shape)
        if where.nnz != data.size:
            # a point twice in one model: the entries add up (no fixed pattern kept)
            return sp.csr_matrix((data, (rows, cols)), shape=shape)
        where.sort_indices()
        cached = (where.data.astype(np.int64), where.indices, where.indptr)
        pr.coupling[(nm, K)] = cached
    order, indices, indptr = cached
    assert data.size == order.size == 3 * n * nm + 3 * P * K
    return sp.csr_matrix((data[order], indices, indptr), shape=shape)


def _reduce_blocks(obs: Observations, state: State, G: np.ndarray | None,
                   hinges: list[Hinge], factor: Factor | None = None) -> Reduced:
    """:func:`reduce` block by block: the normal equations of each row are 3 x 3 (point),
    nm x 3 (model-point) and nm x nm (model) blocks, and eliminating point p couples the models
    of every pair of its rows, N_kl -= E_i D_p^-1 E_j^T (E_i the model-point block of row i).
    The model system is assembled from these blocks only (no sparse products)."""
    n, M, P, nm = obs.model.size, obs.n_models, obs.point_ids.size, obs.n_model_unknowns
    p = obs.point
    rb = _row_blocks(obs, state, G)
    pr = _pairs(obs)
    Sk, Sp = pr.by_model, pr.by_point
    Wh, Am, r = rb.Wh, rb.Am, rb.r
    K = 0 if rb.Au is None else rb.Au.shape[2]
    Au = rb.Au if rb.Au is not None else np.zeros((n, 3, 0))
    WtW = Wh.transpose(0, 2, 1) @ Wh
    D = _sum_by(Sp, WtW)
    D[:, [0, 1, 2], [0, 1, 2]] += obs.ctrl_w
    d_inv = np.linalg.inv(D)  # (P, 3, 3)
    E = -(Am.transpose(0, 2, 1) @ Wh)  # (n, nm, 3) model-point blocks
    Eu = _sum_by(Sp, -(Au.transpose(0, 2, 1) @ Wh))  # (P, K, 3) u-point blocks
    dX = state.X - np.nan_to_num(obs.ctrl_xyz)  # control residuals X - X_ref
    b_p = _sum_by(Sp, np.einsum("nki,nk->ni", Wh, r)) - obs.ctrl_w * dX  # (P, 3)
    Db = np.einsum("pij,pj->pi", d_inv, b_p)
    b_m = -_sum_by(Sk, np.einsum("nka,nk->na", Am, r))  # (M, nm)
    b_u = -np.einsum("nka,nk->a", Au, r)
    AmT = Am.transpose(0, 2, 1)
    Nd = _sum_by(Sk, AmT @ Am)  # (M, nm, nm) model blocks
    N_mu = _sum_by(Sk, AmT @ Au)  # (M, nm, K)
    N_uu = np.einsum("nka,nkb->ab", Au, Au)
    lPl0 = float((r * r).sum() + (obs.ctrl_w * dX * dX).sum())
    n_obs0 = 3 * n + int((obs.ctrl_w > 0).sum()) - 3 * P
    if rb.Wz is not None and rb.rz is not None:  # the RO priors of the model blocks
        assert obs.ro_W is not None and state.z is not None
        Nd[:, 7:, 7:] += np.einsum("kia,kib->kab", rb.Wz, rb.Wz)
        b_m[:, 7:] -= np.einsum("kia,ki->ka", rb.Wz, rb.rz)
        lPl0 += float((rb.rz * rb.rz).sum())
        n_obs0 += 5 * M
    H = E @ d_inv[p]  # (n, nm, 3) E_i D_p^-1
    # eliminate the points from the u columns and the right-hand sides
    N_mu -= _sum_by(Sk, H @ Eu[p].transpose(0, 2, 1))
    N_uu = N_uu - np.einsum("pai,pbi->ab", Eu @ d_inv, Eu)
    b_m -= _sum_by(Sk, np.einsum("nai,ni->na", H, b_p[p]))
    b_u = b_u - np.einsum("pai,pi->a", Eu, Db)
    lPl0 -= float((b_p * Db).sum())
    fixed = 0 if obs.datum in ("control", "strips") else 7
    groups = _group_sums(obs, Au, r, Eu, d_inv, Db, b_p, dX, rb.rz) if obs.datum == "strips" else None
    N_ap = _coupling(obs, pr, E, Eu)
    if factor is not None:  # no model system: the factor of an earlier state serves
        return _eliminate_models(obs, sp.csc_matrix((0, 0)), N_mu.reshape(nm * M, K)[fixed:],
                                 N_uu, b_m.ravel()[fixed:], b_u, lPl0, n_obs0, N_ap, b_p.ravel(),
                                 d_inv, hinges, factor, groups)
    # ... and from the model blocks, pair by pair, in chunks (the products of all pairs at once
    # would be the largest array of the adjustment)
    blocks = np.zeros((pr.starts.size, nm, nm))
    q = pr.i.size
    chunk = max(1, 2**22 // (nm * nm))
    for c0 in range(0, q, chunk):
        c1 = min(q, c0 + chunk)
        prod = (H[pr.i[c0:c1]] @ E[pr.j[c0:c1]].transpose(0, 2, 1)).reshape(c1 - c0, -1)
        b0 = int(np.searchsorted(pr.starts, c0, side="right")) - 1
        b1 = int(np.searchsorted(pr.starts, c1, side="left"))
        # the sum over the pairs of each block: a 0/1 matrix times the products (a sparse
        # product runs in C; np.add.reduceat is slow on many short segments)
        bounds = np.concatenate([np.maximum(pr.starts[b0:b1], c0) - c0, [c1 - c0]])
        S = sp.csr_matrix((np.ones(c1 - c0), np.arange(c1 - c0), bounds), shape=(b1 - b0, c1 - c0))
        blocks[b0:b1] -= (S @ prod).reshape(b1 - b0, nm, nm)
    blocks[pr.diag] += Nd
    N_mm = _model_system(pr, blocks, fixed)
    del blocks  # N_mm holds the entries (no copy kept through the factorisation)
    return _eliminate_models(obs, N_mm, N_mu.reshape(nm * M, K)[fixed:], N_uu,
                             b_m.ravel()[fixed:], b_u, lPl0, n_obs0, N_ap, b_p.ravel(), d_inv,
                             hinges, groups=groups)


def _group_sums(obs: Observations, Au: np.ndarray, r: np.ndarray, Eu: np.ndarray,
                d_inv: np.ndarray, Db: np.ndarray, b_p: np.ndarray, dX: np.ndarray,
                rz: np.ndarray | None) -> GroupSums:
    """The u block, right-hand side, l^T P l and redundancy of every strip of a "strips"
    datum (points eliminated, models not yet): the sums of :func:`_reduce_blocks` by strip."""
    assert obs.strip is not None
    S = int(obs.strip.max()) + 1
    _M, nm = obs.n_models, obs.n_model_unknowns
    gr = obs.strip[obs.model]  # (n,) the strip of each row
    gp = np.zeros(obs.point_ids.size, dtype=np.int64)
    gp[obs.point] = gr  # a point belongs to one strip
    rows, pts = _summing(gr, S), _summing(gp, S)
    N_uu = _sum_by(rows, np.einsum("nka,nkb->nab", Au, Au)) - _sum_by(pts, (Eu @ d_inv) @ Eu.transpose(0, 2, 1))
    b_u = -_sum_by(rows, np.einsum("nka,nk->na", Au, r)) - _sum_by(pts, np.einsum("pai,pi->pa", Eu, Db))
    lPl0 = (np.bincount(gr, (r * r).sum(axis=1), S) + np.bincount(gp, (obs.ctrl_w * dX * dX).sum(axis=1), S)
            - np.bincount(gp, (b_p * Db).sum(axis=1), S))
    n_models = np.bincount(obs.strip, minlength=S)
    n_obs = (3 * np.bincount(gr, minlength=S) + np.bincount(gp, (obs.ctrl_w > 0).sum(axis=1), S)
             - 3 * np.bincount(gp, minlength=S) - nm * n_models)
    if rz is not None:  # the RO priors
        lPl0 += np.bincount(obs.strip, (rz * rz).sum(axis=1), S)
        n_obs += 5 * n_models
    if obs.held_models is not None:
        n_obs += 7 * np.bincount(obs.strip[obs.held_models], minlength=S)
    return GroupSums(obs.strip, N_uu, b_u, lPl0, n_obs.astype(np.int64))


def _model_system(pr: _Pairs, blocks: np.ndarray, fixed: int) -> sp.csc_matrix:
    """The model system from its (b, nm, nm) blocks, the first ``fixed`` unknowns (held by the
    datum) left out, as CSC (the CSR of the symmetric matrix).

    The pattern is that of the numbering (kept with the pairs): the CSC is one gather of the
    blocks' entries into it (scipy's slice and BSR conversion took half a reduction)."""
    nm = blocks.shape[1]
    cached = pr.system.get((nm, fixed))
    if cached is None:
        cached = _system_pattern(pr, nm, fixed)
        pr.system[(nm, fixed)] = cached
    take, indices, indptr = cached
    n = indptr.size - 1
    return sp.csc_matrix((blocks.reshape(-1)[take], indices, indptr), shape=(n, n))


def _system_pattern(pr: _Pairs, nm: int, fixed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each entry of the model system comes from in the flattened blocks, and its CSR
    pattern (sorted columns), the first ``fixed`` rows and columns left out."""
    M = pr.diag.size
    b = pr.block_col.size
    number = np.arange(b * nm * nm, dtype=np.float64).reshape(b, nm, nm)  # exact in float64
    csr = sp.bsr_matrix((number, pr.block_col, pr.indptr), shape=(nm * M, nm * M)).tocsr()
    csr.sort_indices()
    if fixed:
        csr = csr[fixed:, fixed:].tocsr()
        csr.sort_indices()
    return csr.data.astype(np.int64), csr.indices.copy(), csr.indptr.copy()


def _check_rank(lu: Factor, diag: np.ndarray, free: np.ndarray, nm: int = 7, tol: float = 1e-14) -> None:
    """A (numerically) zero pivot: a model whose position is not fixed by its ties.

    Each pivot is compared with the diagonal of its own unknown (the scales of shifts, rotations
    and scale differ by orders of magnitude): a determined unknown keeps a fair share of it.
    """
    weak = lu.weak(tol)
    if weak.size:
        cols = free[weak]
        models = sorted(set((cols // nm).tolist()))
        raise SingularModels(
            f"the block adjustment is singular: {plural(len(models), 'model')} not fixed by "
            "tie points (fewer than three well-spread points shared with the rest, or the "
            "control does not fix the datum)", tuple(models))


def back_substitute(red: Reduced, du: np.ndarray, M: int) -> tuple[np.ndarray, np.ndarray]:
    """Model increments (M, 7 or 12) and point increments (P, 3) for a given du."""
    nm = (red.N_ap.shape[0] - du.size) // M
    if not red.free.size:
        dm_free = np.zeros(0)
    elif red.one_pass:  # N_mm^-1 (b_m - N_mu du) from the solutions of all columns
        X = red.solutions
        dm_free = X[:, -1] - X[:, :-1] @ du
    else:
        dm_free = red.lu.solve(red.b_m - red.N_mu @ du)
    da = np.zeros(nm * M + du.size)
    da[red.free] = dm_free
    da[nm * M:] = du
    dp = np.einsum("pij,pj->pi", red.d_inv, (red.b_p - red.N_ap.T @ da).reshape(-1, 3))
    return da[:nm * M].reshape(M, nm), dp
