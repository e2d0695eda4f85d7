"""Many solutions of the tie pairs at once: all strips (or the block) in one pass over the rows.

The strip solutions of the direct method are small (K <= 15 base parameters, a few hundred tie
pairs each) and many (1000 strips in a block of 100,000 models): solved one by one, the Python
and LAPACK overhead of some twenty small eigenvalue problems and three variance-component
iterations per strip, each passing over every row, dominates.  Here every group's normal
equations are accumulated once, split by axis (DX, DY, DZ rows), in one pass over the rows
grouped in padded pieces; everything else (estimability, variance components, the first test of
the data snooping, the solution, the RMS after) runs on those sums as batched linear algebra
over a leading group axis.  A second pass over the rows gives the normalised residuals and the
redundancy numbers of the snooping test.

:func:`axis_normals` and :func:`first_test` are the two row passes; :func:`estimate_stacked`
is :func:`postcal.fit.solve._estimate` for many fits at once.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..report.results import Solution
from ..stats.normals import Normals, stacked_solve_normals
from .fitter import Fit, Rows
from .selection import Setup, parameter_table, parameter_tables, with_leakage
from .statistics import global_test, variance_estimated

__all__ = ["AxisNormals", "Pieces", "axis_normals", "estimate_fits", "first_test"]

PIECE_PAIRS = 32_768  # tie pairs (padded) gathered at once: about 10 MB of rows at K = 11


@dataclass(frozen=True)
class Pieces:
    """Groups of tie pairs (each a contiguous range, or an index array) cut into pieces of at
    most :data:`PIECE_PAIRS` padded pairs: each piece a few groups' pairs side by side
    (``index`` (c, m), -1 padding) or a part of one large group."""

    n_groups: int
    pieces: tuple[tuple[np.ndarray, np.ndarray], ...]  # (group of each row (c,), index (c, m))

    @classmethod
    def of(cls, groups: list[np.ndarray]) -> Pieces:
        out: list[tuple[np.ndarray, np.ndarray]] = []
        batch: list[int] = []
        width = 0

        def flush() -> None:
            nonlocal batch, width
            if batch:
                idx = np.full((len(batch), width), -1, dtype=np.intp)
                for j, g in enumerate(batch):
                    idx[j, :groups[g].size] = groups[g]
                out.append((np.array(batch, dtype=np.intp), idx))
            batch, width = [], 0

        for g, pairs in enumerate(groups):
            if pairs.size > PIECE_PAIRS:
                flush()
                for a in range(0, pairs.size, PIECE_PAIRS):
                    out.append((np.array([g], dtype=np.intp), pairs[None, a:a + PIECE_PAIRS]))
                continue
            if (len(batch) + 1) * max(width, pairs.size) > PIECE_PAIRS:
                flush()
            batch.append(g)
            width = max(width, pairs.size)
        flush()
        return cls(len(groups), tuple(out))


def _gather(Aw3: np.ndarray, lw3: np.ndarray,
            index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rows (c, m, 3, K), discrepancies (c, m, 3) and mask (c, m) of a piece (padding 0)."""
    mask = index >= 0
    safe = np.where(mask, index, 0)
    A = Aw3[safe]
    L = lw3[safe]
    if not mask.all():
        A[~mask] = 0.0
        L[~mask] = 0.0
    return A, L, mask


@dataclass(frozen=True)
class AxisNormals:
    """Normal equations of S groups of a priori whitened tie-pair rows, per axis (DX, DY, DZ):
    N (S, 3, K, K), n (S, 3, K), lPl (S, 3), pairs (S,)."""

    N: np.ndarray
    n: np.ndarray
    lPl: np.ndarray
    pairs: np.ndarray

    def normals(self, i: int, axes: tuple[int, ...] = (0, 1, 2)) -> Normals:
        """Group ``i``'s normal equations of the rows of ``axes``."""
        ax = list(axes)
        return Normals(self.N[i, ax].sum(axis=0), self.n[i, ax].sum(axis=0),
                       float(self.lPl[i, ax].sum()), int(self.pairs[i]) * len(ax))

    def components(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The sums of the components xy (DX, DY rows) and z (DZ rows): N (S, 2, K, K), n,
        lPl (S, 2) and the rows of each (S, 2)."""
        N = np.stack([self.N[:, 0] + self.N[:, 1], self.N[:, 2]], axis=1)
        n = np.stack([self.n[:, 0] + self.n[:, 1], self.n[:, 2]], axis=1)
        lPl = np.stack([self.lPl[:, 0] + self.lPl[:, 1], self.lPl[:, 2]], axis=1)
        count = np.stack([2 * self.pairs, self.pairs], axis=1).astype(float)
        return N, n, lPl, count


def axis_normals(Aw: np.ndarray, lw: np.ndarray, pieces: Pieces) -> AxisNormals:
    """One pass over the rows: the per-axis normal equations of every group."""
    K = Aw.shape[1]
    p = lw.size // 3
    Aw3, lw3 = Aw.reshape(p, 3, K), lw.reshape(p, 3)
    S = pieces.n_groups
    N = np.zeros((S, 3, K, K))
    n = np.zeros((S, 3, K))
    lPl = np.zeros((S, 3))
    count = np.zeros(S, dtype=np.int64)
    for groups, index in pieces.pieces:
        A, L, mask = _gather(Aw3, lw3, index)
        At = A.transpose(0, 2, 3, 1)  # (c, 3, K, m)
        N[groups] += At @ A.transpose(0, 2, 1, 3)
        n[groups] += (At @ L.transpose(0, 2, 1)[..., None])[..., 0]
        lPl[groups] += (L * L).sum(axis=1)
        count[groups] += mask.sum(axis=1)
    return AxisNormals(N, n, lPl, count)


def first_test(Aw: np.ndarray, lw: np.ndarray, pieces: Pieces, x: np.ndarray, root: np.ndarray,
               s2: np.ndarray, post: np.ndarray, eligible: np.ndarray,
               keep_redundancy: np.ndarray) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """The first test of the data snooping of every group, by one pass over the rows.

    With group g's solution ``x`` (S, K) and base cofactor Q_b = R R^T (``root`` R (S, K, k)) of the rows
    weighted by 1/s2 per axis (``s2`` (S, 3)), the weighted residual v_i = (l_i - a_i x) / s_i,
    the redundancy number r_i = 1 - a_i Q_b a_i^T / s2_i and the normalised residual
    w_i = v_i / sqrt(post_i r_i) (``post`` (S, 3): the a posteriori variance of the row's
    component), tested where r_i > 0.05 and the pair is ``eligible`` (bool per tie pair).

    Returns the largest |w| of each group (S,) and the redundancy numbers (3 per pair, in the
    order of the group's pairs) of the groups in ``keep_redundancy`` (bool (S,)).
    """
    K = Aw.shape[1]
    p = lw.size // 3
    Aw3, lw3 = Aw.reshape(p, 3, K), lw.reshape(p, 3)
    S = pieces.n_groups
    worst = np.zeros(S)
    red: dict[int, list[np.ndarray]] = {}
    sd = np.sqrt(s2)
    ok_post = np.isfinite(post) & (post > 0)
    safe_post = np.where(ok_post, post, 1.0)
    # Q_b = R R^T: one product A [x, R] gives the fitted values and a_i R, whose squares sum
    # to a_i Q_b a_i^T
    XR = np.concatenate([x[:, :, None], root], axis=2)
    for groups, index in pieces.pieces:
        A, L, mask = _gather(Aw3, lw3, index)
        c, m = mask.shape
        flat = A.reshape(c, 3 * m, K)
        P = flat @ XR[groups]  # (c, 3m, 1 + K)
        v = (L - P[:, :, 0].reshape(c, m, 3)) / sd[groups][:, None, :]
        h = (P[:, :, 1:] ** 2).sum(axis=2).reshape(c, m, 3) / s2[groups][:, None, :]
        r = 1.0 - h
        elig = mask & eligible[np.where(mask, index, 0)]
        test = elig[..., None] & (r > 0.05) & ok_post[groups][:, None, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.where(test, np.abs(v) / np.sqrt(safe_post[groups][:, None, :]
                                                  * np.where(test, r, 1.0)), 0.0)
        np.maximum.at(worst, groups, w.reshape(c, -1).max(axis=1) if w.size else 0.0)
        for j, g in enumerate(groups):
            if keep_redundancy[g]:
                red.setdefault(int(g), []).append(r[j][mask[j]].reshape(-1))
    return worst, {g: np.concatenate(parts) for g, parts in red.items()}



def _rms(D: np.ndarray) -> tuple[float, float, float]:
    if D.size == 0:
        return (0.0, 0.0, 0.0)
    x, y, z = (float(v) for v in np.sqrt(np.mean(D * D, axis=0)))
    return (x, y, z)


def estimate_fits(labels: list[str], fits: list[Fit], strips: list[tuple[str, ...]], rows: Rows,
                  setup: Setup, truncation: float,
                  one: Callable[[int], Solution]) -> list[Solution]:
    """The solutions of many fits (``postcal.fit.solve._estimate`` of each), the fits that
    were solved together (their ``axes`` known, their parameter set chosen) by one batched
    solve per parameter set; ``one(i)`` solves fit i on its own (the others).

    Per fit: the estimate on the subspace its a priori normals determine, dof = n - rank,
    Omega = l^T P l - u^T n, sigma0 = sqrt(Omega / dof), the named table, the global test, the
    discrepancy RMS before (from the pairs) and after, sqrt(sd_a^2 (l_a^T l_a - 2 x^T n_a +
    x^T N_a x) / pairs) per axis a from the per-axis a priori normals (the residuals of the
    rows of axis a, unwhitened)."""
    cfg = setup.config
    out: list[Solution | None] = [None] * len(fits)
    by: dict[tuple[tuple[str, ...], bool], list[int]] = {}
    for i, fit in enumerate(fits):
        if fit.axes is None or fit.param is None or not fit.param.names or fit.pairs.size == 0:
            out[i] = one(i)
            continue
        by.setdefault((fit.param.names, fit.normals.N_rank is not None), []).append(i)
    estimated = variance_estimated(cfg) or rows.image_estimated
    sd2 = rows.sd ** 2
    for (_, ranked), members in by.items():
        group = [fits[i] for i in members]
        prm = group[0].param
        assert prm is not None
        N = np.stack([g.normals.N for g in group])
        n = np.stack([g.normals.n for g in group])
        Nr = np.stack([g.normals.rank_matrix for g in group]) if ranked else None
        sol = stacked_solve_normals(N, n, prm, setup.focal_length, setup.tolerance, Nr)
        lPl = np.array([g.normals.lPl for g in group])
        n_obs = np.array([g.normals.n_obs for g in group])
        dof = n_obs - sol.rank
        omega = np.maximum(lPl - (sol.values * (n @ prm.T)).sum(axis=1), 0.0)
        sigma0 = [float(np.sqrt(o / d)) if d > 0 else None for o, d in zip(omega, dof)]
        tables = parameter_tables(sol, sigma0, dof, N, cfg)
        xb = sol.base_values
        Na = np.stack([g.axes[0] for g in group if g.axes is not None])
        na = np.stack([g.axes[1] for g in group if g.axes is not None])
        la = np.stack([g.axes[2] for g in group if g.axes is not None])
        ss = sd2 * np.maximum(la - 2.0 * np.einsum("sak,sk->sa", na, xb)
                              + np.einsum("sk,saki,si->sa", xb, Na, xb), 0.0)
        pairs = np.array([g.pairs.size for g in group])
        after = np.sqrt(ss / pairs[:, None]).tolist()
        # the RMS before from the discrepancies of the pairs of each fit
        sel = np.concatenate([g.pairs for g in group])
        which = np.repeat(np.arange(len(group)), pairs)
        D2 = rows.D[sel] ** 2
        before = np.sqrt(np.column_stack([np.bincount(which, D2[:, a], len(group))
                                          for a in range(3)]) / pairs[:, None]).tolist()
        for j, i in enumerate(members):
            fit = group[j]
            est = sol.estimate(j)
            if not est.estimable.any():
                out[i] = one(i)
                continue
            table = tables[j]
            if table is None:
                table = with_leakage(parameter_table(est, sigma0[j], cfg, int(dof[j])), est,
                                     fit.normals.N, cfg)
            out[i] = Solution(labels[i], est, table, sigma0[j], int(dof[j]), fit.n_obs,
                              fit.pairs.size, tuple(before[j]), tuple(after[j]), strips[i],
                              global_test=global_test(float(omega[j]), int(dof[j]),
                                                      cfg.estimation.alpha, estimated, truncation))
    return [s for s in out if s is not None]
