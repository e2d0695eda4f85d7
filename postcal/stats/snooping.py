"""Data snooping and reliability: Baarda's w test of grouped observations (with the
a posteriori variance, Pope's tau variant; :func:`first_test`: its first test of many groups
in one pass over the rows), the truncation it leaves in clean residuals, the minimal
detectable blunder and the reliability record of the tie pairs, and the robust alternative
(docs/method.md section 8: data snooping, robust alternative, reliability).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.parameters import Parameterisation
from ..results.records import Reliability
from .components import (
    Components,
    component_sums,
    estimate_components,
    estimate_pair_components,
    stacked_components,
)
from .distributions import baarda_delta0, snooping_critical_value
from .multitest import sidak_level
from .normals import Pieces, hat_diagonal, normals, solve_normals, stacked_solve_normals
from .special import normal_cdf
from .whitening import pair_whitening, whiten_pairs

#: non-centrality of Baarda's B method for alpha0 = 0.001 and power 0.80 (4.13)
DELTA0 = baarda_delta0(0.001, 0.20)
BETA0 = 0.20  # type II error of the reliability measures (power 0.80)


@dataclass(frozen=True)
class Snooping:
    """Data snooping of grouped observations (3 whitened rows per tie pair)."""

    keep: np.ndarray  # (g,) bool: the group is kept
    rejected: tuple[tuple[int, float, np.ndarray, np.ndarray], ...]  # (group, w, v_w (3,), r (3,)), in order
    threshold: float  # critical |w|
    redundancy: np.ndarray  # (3g,) redundancy numbers r_i = 1 - h_ii at the final solution (0 for rejected)
    sigma0: float | None  # final a posteriori sd of unit weight (of the rows weighted by the components)
    components: Components | None = None  # estimated during the snooping, if asked for
    rounds: int = 1  # estimate-test rounds (variance components re-estimated after rejections)
    pair_components: Components | None = None  # the same with 3 x 3 pair covariances


def snoop(Aw: np.ndarray, lw: np.ndarray, param: Parameterisation, f: float, tol: float,
          alpha0: float, keep: np.ndarray | None = None, max_rejections: int | None = None,
          group: int = 3, eligible: np.ndarray | None = None,
          components: np.ndarray | None = None, n_components: int = 0,
          start: np.ndarray | None = None, pair_cov: np.ndarray | None = None,
          pair_estimate: np.ndarray | None = None,
          pair_floor: np.ndarray | None = None, pair_hold: bool = True) -> Snooping:
    """Data snooping (Baarda; normalised with the a posteriori variance, i.e. Pope's tau variant,
    because the a priori weights of the discrepancies are often only relative).

    One test per group (a tie pair, ``group`` rows) at level ``alpha0``: the largest of its
    normalised residuals |w_i| = |v_i| / (s_c sqrt(r_i)) against
    :func:`snooping_critical_value` (Sidak over the rows of the group).  s_c^2 = v_c^T v_c / r_c
    is the a posteriori variance of the row's component c (one component, the usual sigma0^2,
    when ``components`` is None).  One group is rejected per step, the largest |w| first.

    Rows with r_i < 0.05 cannot be tested and are skipped, and so are groups not ``eligible``
    (already tested in another solution: testing twice doubles the false alarms).

    Cost: the solution is not repeated after a rejection; the cofactor matrix, the estimate, the
    residuals and the redundancy numbers are downdated by Sherman-Morrison-Woodbury on the
    group's rows a_g (M = I - a_g Q a_g^T, B = A Q a_g^T):
    Q' = Q + Q a_g^T M^-1 a_g Q,  v' = v + B M^-1 v_g,  h'_i = h_i + (B M^-1 B^T)_ii,
    which is O(n K) per rejection.  With ``components`` (row -> component index), the variance
    components are estimated first (:func:`estimate_components`), the rows weighted with them,
    the snooping run, and after rejections the components re-estimated and the snooping repeated,
    until a round rejects nothing (estimate, test, re-estimate); ``start``: starting variance
    factors of the components (e.g. pooled from the strips, for the block).

    With ``pair_cov`` (3, g, 3, 3) instead, each group's covariance is the 3 x 3 sum of the
    components xy, z and image relative to the given rows (:func:`estimate_pair_components`,
    those of ``pair_estimate`` estimated, ``pair_floor`` their floors, ``pair_hold`` whether one
    not significant is held there, ``start`` the starting factors): the rows are whitened pair
    by pair with the estimated covariance and tested as one component, and the components
    re-estimated after rejections in the same way.
    """
    n_groups = lw.size // group
    keep = np.ones(n_groups, dtype=bool) if keep is None else keep.copy()
    k = snooping_critical_value(alpha0, group)
    limit = n_groups if max_rejections is None else max_rejections
    comp = np.zeros(lw.size, dtype=int) if components is None else np.asarray(components)
    n_comp = 1 if components is None else n_components
    testable_groups = np.ones(n_groups, dtype=bool) if eligible is None else eligible
    rejected: list[Any] = []
    pc: Components | None = None
    pair_start = None if start is None else np.asarray(start, dtype=float)
    vc = None if start is None or pair_cov is not None else Components(np.asarray(start, dtype=float),
                                                       np.zeros(n_comp))
    rounds = 0
    while True:
        rounds += 1
        rows = np.repeat(keep, group)
        if components is not None:
            vc = estimate_components(Aw[rows], lw[rows], param, f, tol, comp[rows], n_comp,
                                     start=None if vc is None else vc.variance)
            w_row = 1.0 / np.sqrt(vc.variance[comp])
            A, l = Aw * w_row[:, None], lw * w_row
        elif pair_cov is not None:
            pc = estimate_pair_components(
                Aw[rows], lw[rows], pair_cov[:, keep], param, f, tol,
                np.ones(3, dtype=bool) if pair_estimate is None else pair_estimate,
                np.zeros(3) if pair_floor is None else pair_floor,
                start=pair_start if pc is None else pc.variance, hold=pair_hold)
            Fp, chol = pair_whitening(pair_cov, pc.variance)
            A, l = whiten_pairs(Fp, Aw, lw)
            w_row = np.ones(lw.size)
        else:
            A, l, w_row = Aw, lw, np.ones(lw.size)
        est = solve_normals(normals(A[rows], l[rows]), param, f, tol)
        Qb = param.T @ est.cofactor @ param.T.T
        x = est.base_values
        v = l - A @ x
        h = hat_diagonal(A, Qb)
        dof = int(rows.sum()) - est.rank
        if dof <= 0:
            return Snooping(keep, tuple(rejected), k, np.where(rows, 1.0 - h, 0.0), None, vc, rounds,
                            pc)
        before = len(rejected)
        while True:
            rows = np.repeat(keep, group)
            r = np.where(rows, 1.0 - h, 0.0)
            vv, red = component_sums(np.where(rows, v, 0.0), r, comp, n_comp)
            # a posteriori variance per component (1 with converged components, before any
            # rejection of this round); a component without redundancy cannot be tested
            s2 = np.full(n_comp, np.inf)
            live = red > 1e-9
            s2[live] = vv[live] / red[live]
            sigma0 = float(np.sqrt(vv.sum() / dof))
            testable = rows & (r > 0.05) & np.repeat(testable_groups, group) & np.isfinite(s2[comp])
            testable &= s2[comp] > 0
            w = np.zeros_like(v)
            w[testable] = v[testable] / np.sqrt(s2[comp[testable]] * r[testable])
            worst = int(np.argmax(np.abs(w)))
            if abs(w[worst]) <= k or len(rejected) >= limit or sigma0 == 0:
                break
            g = worst // group
            sl = slice(group * g, group * g + group)
            # residuals in the units of the given rows (before the component weights)
            given = v[sl] / w_row[sl] if pc is None else chol[g] @ v[sl]
            rejected.append((g, float(abs(w[worst])), given, r[sl].copy()))
            keep[g] = False
            # downdate (Sherman-Morrison-Woodbury on the group's rows), no new solution
            ag = A[sl]
            Qa = Qb @ ag.T  # (K, group)
            B = A @ Qa  # (n, group)
            M = np.eye(group) - B[sl]
            Minv_vg = np.linalg.solve(M, v[sl])
            Minv_Bt = np.linalg.solve(M, B.T)  # (group, n)
            v = v + B @ Minv_vg
            h = h + (B * Minv_Bt.T).sum(axis=1)
            Qb = Qb + Qa @ np.linalg.solve(M, Qa.T)
            dof -= group
            if dof <= 0:
                rows = np.repeat(keep, group)
                return Snooping(keep, tuple(rejected), k, np.where(rows, 1.0 - h, 0.0), None, vc,
                                rounds, pc)
        rows = np.repeat(keep, group)
        r = np.where(rows, 1.0 - h, 0.0)
        estimated = components is not None or pair_cov is not None
        if not estimated or len(rejected) == before or len(rejected) >= limit or rounds >= 20:
            return Snooping(keep, tuple(rejected), k, r, sigma0, vc, rounds, pc)


def stacked_snoop(A: np.ndarray, L: np.ndarray, mask: np.ndarray, eligible: np.ndarray,
                  param: Parameterisation, f: float, tol: float, alpha0: float,
                  start: np.ndarray) -> list[Snooping | None]:
    """:func:`snoop` of c groups of tie pairs at once, with the variance components xy (DX, DY
    rows) and z (DZ rows) estimated from ``start`` (c, 2): the same rounds (estimate the
    components, solve, reject the largest |w| above k one pair at a time with the
    Sherman-Morrison-Woodbury downdate, estimate again after rejections, until a round rejects
    nothing), each step batched over the groups still at it.

    ``A`` (c, m, 3, K) and ``L`` (c, m, 3) are the a priori whitened rows of each group's pairs
    (padding zero, ``mask`` (c, m) False), ``eligible`` (c, m) the pairs that may be tested.  The
    components come from each group's normal equations split by component
    (:func:`~postcal.stats.components.stacked_components`, to the ``rtol`` 1e-5 of
    :func:`~postcal.stats.components.estimate_components`), the solution from the weighted sums
    (:func:`~postcal.stats.normals.stacked_solve_normals`): the numbers of :func:`snoop` up to
    rounding.  A group whose residuals are at the rounding level (noise-free) is None: it is
    for :func:`snoop` to decide.
    """
    c, m, _, K = A.shape
    n = 3 * m
    A2, L2 = A.reshape(c, n, K), L.reshape(c, n)
    z = np.tile([False, False, True], m)  # the DZ rows (component z; the others xy)
    sizes = mask.sum(axis=1)  # each group's pairs first, then its padding
    k = snooping_critical_value(alpha0, 3)
    keep = mask.copy()
    test_rows = np.repeat(eligible & mask, 3, axis=1)
    s2 = np.array(start, dtype=float, copy=True)
    red_c = np.zeros((c, 2))
    rejected: list[list[Any]] = [[] for _ in range(c)]
    out: list[Snooping | None] = [None] * c
    live = np.ones(c, dtype=bool)
    rounds = 0
    while live.any() and rounds < 20:
        rounds += 1
        g = np.flatnonzero(live)
        rows = np.repeat(keep[g], 3, axis=1)
        # each group's sums over its own rows: the numbers do not depend on the groups it is
        # batched with (a batched product's would, by the padding)
        Nc, nc, lc = np.zeros((g.size, 2, K, K)), np.zeros((g.size, 2, K)), np.zeros((g.size, 2))
        for at, grp in enumerate(g.tolist()):
            n_i = 3 * int(sizes[grp])
            Ak = A2[grp, :n_i] * rows[at, :n_i, None]
            Lk = L2[grp, :n_i] * rows[at, :n_i]
            for c_, sel in enumerate((~z[:n_i], z[:n_i])):  # the rows of xy, of z
                At, Lt = Ak[sel], Lk[sel]
                Nc[at, c_], nc[at, c_], lc[at, c_] = At.T @ At, At.T @ Lt, Lt @ Lt
        kept = keep[g].sum(axis=1).astype(float)
        sc, flat = stacked_components(Nc, nc, lc, np.stack([2 * kept, kept], axis=1), param, f,
                                      tol, s2[g], rtol=1e-5)
        s2[g], red_c[g] = sc.variance, sc.redundancy
        live[g[flat]] = False  # noise-free: for snoop (out stays None)
        w = 1.0 / s2[g]
        sol = stacked_solve_normals((Nc * w[:, :, None, None]).sum(axis=1),
                                    (nc * w[:, :, None]).sum(axis=1), param, f, tol)
        w_row = np.where(z[None, :], np.sqrt(w[:, 1:2]), np.sqrt(w[:, 0:1]))  # (a, n)
        Aw = A2[g] * w_row[..., None]
        x, Qb = sol.base_values, sol.base_cofactor
        v, h = np.zeros(Aw.shape[:2]), np.zeros(Aw.shape[:2])
        for j, i in enumerate(g.tolist()):  # each group's own rows (not its padding)
            n_i = 3 * int(sizes[i])
            v[j, :n_i] = L2[i, :n_i] * w_row[j, :n_i] - Aw[j, :n_i] @ x[j]
            h[j, :n_i] = ((Aw[j, :n_i] @ Qb[j]) * Aw[j, :n_i]).sum(axis=1)
        dof = rows.sum(axis=1) - sol.rank
        for j in np.flatnonzero(~flat).tolist():
            i = int(g[j])
            before = len(rejected[i])
            sigma0, dof_j = 0.0, int(dof[j])
            n_i = 3 * int(sizes[i])  # the group's own rows (views: updated in place)
            if dof_j > 0:
                sigma0, dof_j = _reject_rows(Aw[j, :n_i], v[j, :n_i], h[j, :n_i], Qb[j],
                                             w_row[j, :n_i], keep[i, :n_i // 3],
                                             test_rows[i, :n_i], z[:n_i], k, dof_j, rejected[i])
            if dof_j <= 0:  # no redundancy left: as snoop, without sigma0
                rj = np.repeat(keep[i], 3)
                out[i] = Snooping(keep[i].copy(), tuple(rejected[i]), k,
                                  np.where(rj, 1.0 - h[j], 0.0), None,
                                  Components(s2[i].copy(), red_c[i].copy()), rounds)
                live[i] = False
            elif len(rejected[i]) == before or rounds >= 20:
                rj = np.repeat(keep[i], 3)
                out[i] = Snooping(keep[i].copy(), tuple(rejected[i]), k,
                                  np.where(rj, 1.0 - h[j], 0.0), sigma0,
                                  Components(s2[i].copy(), red_c[i].copy()), rounds)
                live[i] = False
    return out


def _reject_rows(A: np.ndarray, v: np.ndarray, h: np.ndarray, Qb: np.ndarray, w_row: np.ndarray,
                 keep: np.ndarray, test_rows: np.ndarray, z: np.ndarray, k: float, dof: int,
                 rejected: list[Any]) -> tuple[float, int]:
    """The rejections of one round of :func:`snoop` on one group (its weighted rows ``A``,
    residuals ``v``, hat diagonal ``h`` and base cofactor ``Qb``, updated in place, as
    ``keep`` and ``rejected``): the largest |w| above k one pair at a time, each by the
    Sherman-Morrison-Woodbury downdate.  Returns the last sigma0 and the dof left."""
    comp = z.astype(int)
    while True:
        rows = np.repeat(keep, 3)
        r = np.where(rows, 1.0 - h, 0.0)
        vv, red = component_sums(np.where(rows, v, 0.0), r, comp, 2)
        s2 = np.full(2, np.inf)
        live = red > 1e-9
        s2[live] = vv[live] / red[live]
        sigma0 = float(np.sqrt(vv.sum() / dof))
        testable = rows & (r > 0.05) & test_rows & np.isfinite(s2[comp]) & (s2[comp] > 0)
        w = np.zeros_like(v)
        w[testable] = v[testable] / np.sqrt(s2[comp[testable]] * r[testable])
        worst = int(np.argmax(np.abs(w)))
        if abs(w[worst]) <= k or sigma0 == 0:
            return sigma0, dof
        g = worst // 3
        sl = slice(3 * g, 3 * g + 3)
        rejected.append((g, float(abs(w[worst])), v[sl] / w_row[sl], r[sl].copy()))
        keep[g] = False
        ag = A[sl]
        Qa = Qb @ ag.T  # (K, 3)
        B = A @ Qa  # (n, 3)
        Minv = np.linalg.inv(np.eye(3) - B[sl])  # 3 x 3
        BM = B @ Minv
        v += BM @ v[sl]
        h += (BM * B).sum(axis=1)
        Qb += (Qa @ Minv) @ Qa.T
        dof -= 3
        if dof <= 0:
            return sigma0, dof


def minimal_detectable_blunder(redundancy: np.ndarray, sd: np.ndarray, s0: float,
                               delta0: float = DELTA0) -> np.ndarray:
    """Baarda's internal reliability: MDB = delta0 s0 sd / sqrt(r) (same unit as sd; inf where
    r ~ 0: a blunder there cannot be detected)."""
    r = np.asarray(redundancy, dtype=float)
    ok = r > 1e-6
    return np.where(ok, delta0 * s0 * sd / np.sqrt(np.where(ok, r, 1.0)), np.inf)


def snooping_truncation(alpha0: float, group: int = 3) -> float:
    """Expected v^T P v per redundancy left after data snooping of clean data, relative to 1.

    Snooping removes the groups with a normalised residual beyond k (:func:`snooping_critical_value`):
    the kept rows are normal variates truncated at +-k, whose mean square is
    tau = 1 - 2 k phi(k) / (2 Phi(k) - 1) (0.9954 for alpha0 = 0.001 and 3 rows).  Over 10^5
    observations that 0.5 % would fail a global test of correct a priori sd; the test divides
    Omega by tau.
    """
    k = snooping_critical_value(alpha0, group)
    phi = np.exp(-0.5 * k * k) / np.sqrt(2 * np.pi)
    return float(1.0 - 2.0 * k * phi / (2.0 * normal_cdf(k) - 1.0))


def robust_weights(Aw: np.ndarray, lw: np.ndarray, param: Parameterisation, f: float, tol: float,
                   method: str, keep: np.ndarray, group: int = 3, iterations: int = 30,
                   c: float | None = None) -> tuple[np.ndarray, float | None]:
    """Iteratively reweighted least squares; returns weight factors (one per row) and sigma0.

    Standardised residual u = v / (s0 sqrt(r)) with s0 from the median absolute residual
    (1.4826 MAD, not inflated by the outliers).  Huber: w = min(1, c/|u|), c = 1.5; Danish
    (Krarup): w = 1 for |u| <= c, exp(1 - (u/c)^2) beyond, c = 2.5.  Rows of groups not kept
    have weight 0.
    """
    c = c if c is not None else (1.5 if method == "huber" else 2.5)
    base = np.repeat(keep, group).astype(float)
    w = base.copy()
    s0 = None
    for _ in range(iterations):
        sw = np.sqrt(w)
        est = solve_normals(normals(Aw * sw[:, None], lw * sw), param, f, tol)
        Qb = param.T @ est.cofactor @ param.T.T
        v = lw - Aw @ est.base_values
        r = np.clip(1.0 - w * hat_diagonal(Aw, Qb), 0.05, 1.0)
        live = base > 0
        s0 = float(1.4826 * np.median(np.abs(v[live]))) or 1e-300
        u = np.abs(v) / (s0 * np.sqrt(r))
        if method == "huber":
            new = np.minimum(1.0, c / np.maximum(u, 1e-300))
        else:
            new = np.where(u <= c, 1.0, np.exp(1.0 - (u / c) ** 2))
        new *= base
        if np.abs(new - w).max() < 1e-4:
            return new, s0
        w = new
    return w, s0


def reliability(sd: np.ndarray, idx: np.ndarray, res: Snooping, alpha0: float) -> Reliability:
    """Redundancy numbers and minimal detectable blunders (m) of the tie pairs of a solution.

    delta0 belongs to the test actually made: the per-row level of the snooping (Sidak over the
    3 rows of a pair, so that delta0 = critical |w| + Phi^-1(1 - beta0)) and beta0 = 0.20.  With
    estimated variance components the sd of a discrepancy is the a priori one (``sd``: of DX,
    DY, DZ, m) times its factor; ``idx``: the tie pairs of the snooped rows.
    """
    if res.sigma0 is None:
        raise ValueError("reliability needs the sigma0 of the snooping")
    r = res.redundancy.reshape(-1, 3)[res.keep]
    sd = sd if res.components is None else sd * res.components.factor[[0, 0, 1]]
    alpha_row = sidak_level(alpha0, 3)
    delta0 = baarda_delta0(alpha_row, BETA0)
    mdb = minimal_detectable_blunder(r, sd[None, :], res.sigma0, delta0)
    finite = np.where(np.isfinite(mdb), mdb, np.nan)
    per_pair = None
    if r.shape[0] <= 10_000:  # per pair only where the report stays readable
        per_pair = {"index": idx[res.keep].tolist(), "redundancy": np.round(r, 4).tolist(),
                    "mdb_m": np.round(np.where(np.isfinite(mdb), mdb, -1), 4).tolist()}
    return Reliability(
        delta0, alpha_row, BETA0, res.threshold, res.sigma0, int(r.shape[0]),
        {"mean": float(r.mean()), "min": float(r.min()), "max": float(r.max())},
        {k: {"median": float(np.nanmedian(finite[:, i])), "max": float(np.nanmax(finite[:, i]))}
         for i, k in enumerate("xyz")} if r.size else {},
        int((~np.isfinite(mdb)).any(axis=1).sum()), per_pair)


def first_test(take: Callable[[np.ndarray], tuple[np.ndarray, ...]], pieces: Pieces,
               x: np.ndarray, root: np.ndarray, s2: np.ndarray, post: np.ndarray,
               eligible: np.ndarray,
               keep_redundancy: np.ndarray) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """The first test of the data snooping of every group, by one pass over the rows
    (``take``: the rows of a piece of pairs, as :func:`~postcal.stats.normals.gather`).

    With group g's solution ``x`` (S, K) and base cofactor Q_b = R R^T (``root`` R (S, K, k)) of the rows
    weighted by 1/s2 per axis (``s2`` (S, 3)), the weighted residual v_i = (l_i - a_i x) / s_i,
    the redundancy number r_i = 1 - a_i Q_b a_i^T / s2_i and the normalised residual
    w_i = v_i / sqrt(post_i r_i) (``post`` (S, 3): the a posteriori variance of the row's
    component), tested where r_i > 0.05 and the pair is ``eligible`` (bool per tie pair).

    Returns the largest |w| of each group (S,) and the redundancy numbers (3 per pair, in the
    order of the group's pairs) of the groups in ``keep_redundancy`` (bool (S,)).
    """
    K = x.shape[1]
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
        A, L, mask = take(index)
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
