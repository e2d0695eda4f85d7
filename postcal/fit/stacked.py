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

:func:`axis_normals` and :func:`postcal.stats.snooping.first_test` are the two row passes (over
the rows gathered by :class:`postcal.stats.normals.Pieces`); :func:`stacked_solutions` is
:func:`postcal.fit.solve.solution_of` for many fits at once.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..results.solution import Solution
from ..stats.normals import PIECE_PAIRS, Normals, Pieces, stacked_solve_normals
from .fitter import Fit, Rows
from .selection import Setup, parameter_table, parameter_tables, with_leakage
from .statistics import global_tests, variance_estimated

__all__ = ["AxisNormals", "Take", "axis_normals", "batches", "stacked_solutions", "windows"]

Take = Callable[[np.ndarray], tuple[np.ndarray, ...]]  # the rows of a padded piece of pairs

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


def axis_normals(take: Take, K: int, pieces: Pieces) -> AxisNormals:
    """One pass over the rows: the per-axis normal equations of every group (``take``: the
    rows of a piece, :meth:`postcal.fit.fitter.Rows.take`)."""
    S = pieces.n_groups
    N = np.zeros((S, 3, K, K))
    n = np.zeros((S, 3, K))
    lPl = np.zeros((S, 3))
    count = np.zeros(S, dtype=np.int64)
    for groups, index in pieces.pieces:
        A, L, mask = take(index)
        At = A.transpose(0, 2, 3, 1)  # (c, 3, K, m)
        N[groups] += At @ A.transpose(0, 2, 1, 3)
        n[groups] += (At @ L.transpose(0, 2, 1)[..., None])[..., 0]
        lPl[groups] += (L * L).sum(axis=1)
        count[groups] += mask.sum(axis=1)
    return AxisNormals(N, n, lPl, count)




def windows(groups: list[np.ndarray], size: int | None) -> list[tuple[list[int], int, int]]:
    """The groups (each a contiguous range of pairs, in order) in windows of consecutive pairs:
    their positions, first pair and last pair + 1.  ``size`` None: one window of all; else runs
    of whole groups of about ``size`` pairs along the pieces of :class:`Pieces` (so that the
    pieces of each window are those of all the groups: the same sums)."""
    if not groups:
        return []
    sizes = [g.size for g in groups]
    first = [int(g[0]) if g.size else -1 for g in groups]
    parts: list[list[int]] = []
    if size is None:
        parts = [list(range(len(groups)))]
    else:
        part: list[int] = []
        count = 0
        for members, _ in Pieces.of(groups).pieces:
            new = [int(g) for g in members if not part or int(g) > part[-1]]
            if part and new and count >= size:
                parts.append(part)
                part, count = [], 0
            part += new
            count += sum(sizes[g] for g in new)
        parts.append(part)
    out = []
    for part in parts:
        starts = [first[g] for g in part if sizes[g]]
        ends = [first[g] + sizes[g] for g in part if sizes[g]]
        out.append((part, min(starts) if starts else 0, max(ends) if ends else 0))
    return out


def batches(sizes: list[int]) -> list[list[int]]:
    """Consecutive groups (their positions) padded to the largest of a batch, each batch of at
    most :data:`~postcal.stats.normals.PIECE_PAIRS` padded pairs (or one group)."""
    out: list[list[int]] = []
    batch: list[int] = []
    width = 0
    for i, size in enumerate(sizes):
        if batch and (len(batch) + 1) * max(width, size) > PIECE_PAIRS:
            out.append(batch)
            batch, width = [], 0
        batch.append(i)
        width = max(width, size)
    if batch:
        out.append(batch)
    return out


def stacked_solutions(labels: list[str], fits: list[Fit], strips: list[tuple[str, ...]],
                      rows: Rows, setup: Setup, truncation: float,
                      one: Callable[[int], Solution]) -> list[Solution]:
    """The solutions of many fits (``postcal.fit.solve.solution_of`` of each), the fits that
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
        tests = global_tests(omega, dof, cfg.estimation.alpha, estimated, truncation)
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
                              global_test=tests[j])
    return [s for s in out if s is not None]
