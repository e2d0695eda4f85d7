"""The diagonal blocks of N^-1 from a triangular factor: Takahashi's recurrences on its supernodes
(the selected inverse of :meth:`postcal.linalg.sparse.Factor.inverse_blocks`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .ordering import SingularError, concat_ranges

_BAND_PANEL = 4  # the selected inverse of a banded factor: panels of a quarter band


@dataclass(frozen=True)
class Supernodes:
    """A lower triangular factor L (elimination order) as dense supernodes, for
    :func:`takahashi`.

    Supernode s holds the columns bounds[s] ... bounds[s + 1] - 1; ``rows(s)`` its rows in the
    pattern of L (ascending, its own columns first); ``block(s)`` the dense (rows, columns)
    part of L there.  ``perm[i]``: the original unknown eliminated i-th.
    """

    bounds: np.ndarray
    rows: Callable[[int], np.ndarray]
    block: Callable[[int], np.ndarray]
    perm: np.ndarray


def takahashi(sn: Supernodes, Q: np.ndarray,
              seed: dict[int, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Blocks Z[Q_i, Q_i] of Z = (L L^T)^-1 (elimination numbering, Q of shape (k, size)) by
    Takahashi's recurrences over the supernodes (see :meth:`Factor.inverse_blocks`).

    ``seed``: the blocks Z[rows(s), columns of s] of supernodes whose Z is known already (the
    interface of a sub-block, from the interface's own selected inverse); the recurrences start
    from them instead of from L.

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
        if seed is not None and s in seed:
            Z[s] = seed[s]
            _pick(Z[s], rows, c0, sel=order[qbound[s]:qbound[s + 1]], qa=qa, qb=qb, vals=vals)
            continue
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
        _pick(Zs, rows, c0, sel=order[qbound[s]:qbound[s + 1]], qa=qa, qb=qb, vals=vals)
        for t in drop[dbound[s]:dbound[s + 1]].tolist():
            Z.pop(int(t), None)
    out = vals.reshape(k, size, size)
    if not closed:
        return out, np.zeros(k, dtype=bool)
    ok: np.ndarray = np.asarray(~np.isnan(out).any(axis=(1, 2)))
    return out, ok


def _pick(Zs: np.ndarray, rows: np.ndarray, c0: int, sel: np.ndarray, qa: np.ndarray,
          qb: np.ndarray, vals: np.ndarray) -> None:
    """vals[sel] <- the entries (qa, qb) of a supernode's block Zs (rows ``rows``, columns from
    c0) where they are in its pattern."""
    if sel.size:
        pos = np.minimum(np.searchsorted(rows, qa[sel]), rows.size - 1)
        hit = rows[pos] == qa[sel]
        vals[sel[hit]] = Zs[pos[hit], qb[sel[hit]] - c0]


def band_supernodes(cb: np.ndarray, perm: np.ndarray) -> Supernodes:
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

    return Supernodes(bounds, rows, block, perm)


def csc_supernodes(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray,
                    perm: np.ndarray) -> Supernodes:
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

    return Supernodes(bounds, rows, block, perm)
