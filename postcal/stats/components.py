"""Variance components (docs/method.md section 7.4): the one result type :class:`Components`
that every estimator returns, the direct method's estimators (the factors of observation
groups by Helmert's estimate in Foerstner's iteration, of many groups at once from their normal
equations, and of correlated tie pairs whose 3 x 3 covariance is a sum of components), and
:func:`records`, the one function that makes their record in report.json.  The rigorous
method's estimator (BIQUE with the exact covariance) is :func:`postcal.adjustment.variance.estimate`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.parameters import FloatArray, Parameterisation
from ..results.records import ComponentsRecord
from .normals import hat_diagonal, normals, solve_normals, stacked_solve_normals
from .whitening import pair_whitening, whiten_pairs

COMPONENTS = ("xy", "z", "image")  # the names of the components, in their order


@dataclass(frozen=True)
class Components:
    """Variance components, as every estimator of postcal returns them: the direct method's
    factors of the DX, DY and DZ rows (:func:`estimate_components`, :func:`stacked_components`),
    of its correlated tie pairs (:func:`estimate_pair_components`) and the rigorous method's
    variances of the model and image coordinates (:func:`postcal.adjustment.variance.estimate`).

    Component c is ``COMPONENTS[c]``.  ``variance`` is s_c^2: a factor of the a priori variance
    (direct method) or the variance itself (rigorous: m^2, m^2 and (sd of an image coordinate /
    focal length)^2); the a posteriori sd of an observation of component c is ``factor[c]``
    times its a priori sd (direct) or ``factor[c]`` itself (rigorous).

    Two precisions, as the estimators give them: without ``cov`` each s_c^2 is a chi-square
    with r_c (``redundancy``) degrees of freedom scaled by s_c^2 / r_c (Helmert's estimate of
    groups of independent rows); with ``cov`` (the components of correlated pairs, estimated
    jointly) the sd of s_c^2 is the root of its diagonal.
    """

    variance: np.ndarray  # (C,) s_c^2
    # (C,) partial redundancy r_c = sum of the redundancy numbers of the rows of c, or the
    # effective redundancy 2 s_c^2 / Var(s_c^2) of a jointly estimated component (0: not free)
    redundancy: np.ndarray
    cov: np.ndarray | None = None  # (C, C) covariance of the free s_c^2 (2 S^-1; zero elsewhere)
    estimated: np.ndarray | None = None  # (C,) bool: asked to be estimated (None: all)
    free: np.ndarray | None = None  # (C,) bool: estimated and significant (None: all estimated)
    # (C,) s_c tr(R U_c): the redundancy of the rows taken by c (jointly estimated components)
    share: np.ndarray = field(default_factory=lambda: np.zeros(0))
    iterations: int = 0

    @property
    def estimated_mask(self) -> np.ndarray:
        """(C,) bool: the components estimated from the data (the others given)."""
        if self.estimated is None:
            return np.ones(np.shape(self.variance)[-1], dtype=bool)
        return self.estimated

    @property
    def free_mask(self) -> np.ndarray:
        """(C,) bool: estimated and significant (the others given or held at their floor)."""
        return self.estimated_mask if self.free is None else self.free

    @property
    def estimated_names(self) -> tuple[str, ...]:
        return tuple(n for n, e in zip(COMPONENTS, self.estimated_mask) if e)

    @property
    def held_names(self) -> tuple[str, ...]:
        """Estimated but not significant: held at their floor."""
        return tuple(n for n, e, f in zip(COMPONENTS, self.estimated_mask, self.free_mask)
                     if e and not f)

    @property
    def factor(self) -> np.ndarray:
        """sd factors s_c."""
        s: FloatArray = np.sqrt(self.variance)
        return s

    @property
    def variance_sd(self) -> np.ndarray:
        """sd of s_c^2: s_c^2 sqrt(2 / r_c) (inf without redundancy), or from ``cov`` (0 where
        not free)."""
        return self.precision()[1]

    @property
    def factor_sd(self) -> np.ndarray:
        """sd of s_c by linear propagation: s_c / sqrt(2 r_c), or sd(s_c^2) / (2 s_c)."""
        return self.precision()[3]

    def precision(self, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                     np.ndarray]:
        """s_c^2 / ``scale``, its sd, the sd factor sqrt(s_c^2 / scale) and its sd (e.g. the
        components of the kept pairs divided by the mean square tau that the snooping keeps)."""
        var = self.variance / scale
        s: FloatArray = np.sqrt(var)
        if self.cov is None:
            r = self.redundancy
            pos = r > 0
            safe = np.where(pos, r, 1.0)
            return (var, np.where(pos, var * np.sqrt(2.0 / safe), np.inf), s,
                    np.where(pos, s / np.sqrt(2.0 * safe), np.inf))
        var_sd: FloatArray = np.sqrt(np.abs(np.diag(self.cov))) / scale
        return var, var_sd, s, var_sd / (2.0 * np.maximum(s, 1e-300))

    def sd_of_sd(self, i: int, value: float) -> float | None:
        """sd of an estimated sd ``value`` of component i: value / sqrt(2 r_i) (the delta method
        on Var(s_i^2) = 2 s_i^4 / r_i); None without redundancy."""
        r = float(self.redundancy[i]) if i < len(self.redundancy) else 0.0
        return float(value / np.sqrt(2 * r)) if r > 0 else None


def component_sums(v: np.ndarray, r: np.ndarray, group: np.ndarray,
                   n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Per group: v^T v and the partial redundancy sum(r_i)."""
    return (np.bincount(group, weights=v * v, minlength=n_groups),
            np.bincount(group, weights=r, minlength=n_groups))


def estimate_components(Aw: np.ndarray, lw: np.ndarray, param: Parameterisation, f: float,
                        tol: float, group: np.ndarray, n_groups: int, iterations: int = 30,
                        start: np.ndarray | None = None, rtol: float = 1e-5) -> Components:
    """Variance components of observation groups (e.g. planimetric and height discrepancies).

    Iterated estimation s_g^2 <- s_g^2 (v_g^T P_g v_g / r_g), with v and the redundancy numbers
    r_i = 1 - h_ii of the solution weighted by 1/s_g^2 and r_g = sum_{i in g} r_i, until the
    ratios are 1 within ``rtol`` (Foerstner's form of Helmert's estimator; at convergence it is
    Helmert's).  Groups whose redundancy vanishes keep their factor.
    """
    s2 = np.ones(n_groups) if start is None else np.asarray(start, dtype=float).copy()
    red = np.zeros(n_groups)
    for _ in range(iterations):
        w = 1.0 / np.sqrt(s2[group])
        A, l = Aw * w[:, None], lw * w
        est = solve_normals(normals(A, l), param, f, tol)
        Qb = param.T @ est.cofactor @ param.T.T
        v = l - A @ est.base_values
        vv, red = component_sums(v, 1.0 - hat_diagonal(A, Qb), group, n_groups)
        if (v @ v) <= 1e-18 * (l @ l):
            break  # noise-free at rounding level: the residuals say nothing about the ratio
        live = red > 1e-9
        ratio = np.ones(n_groups)
        ratio[live] = vv[live] / red[live]
        new = s2 * ratio
        if not np.isfinite(new).all() or new.max() <= 0:
            break
        # a component at zero would get infinite weight: sd factors more than 10 apart are not
        # data but rounding or linearisation error (noise-free blocks)
        s2 = np.maximum(new, 1e-2 * new.max())
        if np.abs(ratio - 1).max() < rtol:
            break
    return Components(s2, red)


def stacked_components(Nc: np.ndarray, nc: np.ndarray, lc: np.ndarray, count: np.ndarray,
                       param: Parameterisation, f: float, tol: float,
                       start: np.ndarray | None = None, iterations: int = 30,
                       rtol: float = 1e-5) -> tuple[Components, np.ndarray]:
    """:func:`estimate_components` of S groups at once, from each group's normal equations
    split by component: Nc (S, C, K, K), nc (S, C, K), lc (S, C) (a priori whitened rows of
    component c) and ``count`` (S, C) rows per component.

    With the rows of component c weighted by 1/s_c^2 the solution x, its base cofactor Q_b and
    per component v_c^T v_c = (l_c - 2 x^T n_c + x^T N_c x) / s_c^2 and the partial
    redundancy r_c = count_c - tr(Q_b N_c) / s_c^2 follow from these sums alone (O(K^2) per
    group, no pass over the rows); the iteration s_c^2 <- s_c^2 v_c^T v_c / r_c is the same,
    each group stopping when its ratios are 1 within ``rtol``.

    Returns the components of every group, a stack (factors s^2 (S, C), the partial
    redundancies (S, C) of the last iteration; row g is group g's :class:`Components`), and a
    mask (S,) of the groups whose residuals are at the rounding level of these sums (a
    noise-free group: there :func:`estimate_components` must decide on the rows).
    """
    S, C = lc.shape
    s2 = np.ones((S, C)) if start is None else np.array(start, dtype=float, copy=True)
    red = np.zeros((S, C))
    active = np.ones(S, dtype=bool)
    flat = np.zeros(S, dtype=bool)
    for _ in range(iterations):
        a = np.flatnonzero(active)
        if a.size == 0:
            break
        w = 1.0 / s2[a]  # (a, C)
        N = (Nc[a] * w[:, :, None, None]).sum(axis=1)
        n = (nc[a] * w[:, :, None]).sum(axis=1)
        est = stacked_solve_normals(N, n, param, f, tol)
        x, Qb = est.base_values, est.base_cofactor
        xNx = np.einsum("ak,acki,ai->ac", x, Nc[a], x)
        vv = (lc[a] - 2.0 * np.einsum("ak,ack->ac", x, nc[a]) + xNx) * w
        red[a] = count[a] - np.einsum("aki,acik->ac", Qb, Nc[a]) * w
        ll = (lc[a] * w).sum(axis=1)
        # residuals at the rounding level of l^T P l: not resolved by the normal equations
        low = vv.sum(axis=1) <= 1e-11 * ll
        flat[a[low]] = True
        active[a[low]] = False
        live = red[a] > 1e-9
        ratio = np.where(live, vv / np.where(live, red[a], 1.0), 1.0)
        new = s2[a] * ratio
        bad = ~np.isfinite(new).all(axis=1) | (new.max(axis=1) <= 0) | low
        upd = ~bad
        new_ok = new[upd]
        s2[a[upd]] = np.maximum(new_ok, 1e-2 * new_ok.max(axis=1, keepdims=True))
        active[a[bad]] = False
        done = upd & (np.abs(ratio - 1).max(axis=1) < rtol)
        active[a[done]] = False
    return Components(s2, red), flat


# --- variance components of correlated tie pairs (image noise) ----------------------------------

def estimate_pair_components(Aw: np.ndarray, lw: np.ndarray, V: np.ndarray,
                             param: Parameterisation, f: float, tol: float,
                             estimate: np.ndarray, floor: np.ndarray,
                             start: np.ndarray | None = None, iterations: int = 30,
                             rtol: float = 1e-3, hold: bool = True) -> Components:
    """Variance factors of tie pairs whose 3 x 3 covariance is a sum of components,
    Sigma_p = sum_k s_k V_k,p (rows ``Aw``, ``lw`` relative to which V is given: V = I at s = 1
    for a priori whitened rows).

    Helmert's estimate with full 3 x 3 blocks: with the rows whitened pair by pair
    (F Sigma_p F^T = I), U_k = F V_k F^T, the whitened residuals v and the hat blocks H_p of the
    pairs,

        q_k = sum_p v_p^T U_k,p v_p,   r_k = sum_p tr((I - H_p) U_k,p),
        S_ab = sum_p tr((I - H_p) U_a,p (I - H_p) U_b,p)

    (the off-diagonal hat blocks, of the order of parameters / pairs, neglected), the free s
    move by S^-1 (q - r) until q = r: the fixed point of Foerstner's s_k <- s_k v^T P V_k P v /
    tr(R V_k P) generalised to the 3 x 3 blocks (unbiased: E q_k = r_k), reached in a few steps
    where that iteration creeps.  The covariance of the s_k is 2 S^-1.  A
    component that would fall below its ``floor`` is held there for the step; after convergence
    one whose estimate is under twice its sd, or under four times its floor, is not significant:
    held at its floor and the others re-estimated (noise-free data would drive a component to
    zero).  Components not in ``estimate`` keep their ``start`` (default 1).  Without ``hold``
    (small solutions, e.g. one strip, where a real component can miss the test) every component
    keeps its estimate.
    """
    est_mask = np.asarray(estimate, dtype=bool)
    low = np.asarray(floor, dtype=float)
    s = np.ones(3) if start is None else np.asarray(start, dtype=float).copy()
    s = np.where(est_mask, np.maximum(s, low), s)
    free = est_mask.copy()
    g = lw.size // 3
    eye = np.eye(3)
    total = 0
    S = np.eye(3)
    share = np.zeros(3)
    for _ in range(3):
        for _ in range(iterations):
            total += 1
            F, _ = pair_whitening(V, s)
            A, l = whiten_pairs(F, Aw, lw)
            sol = solve_normals(normals(A, l), param, f, tol)
            Qb = param.T @ sol.cofactor @ param.T.T
            v = (l - A @ sol.base_values).reshape(g, 3)
            A3 = A.reshape(g, 3, -1)
            Rb = eye - (A @ Qb).reshape(g, 3, -1) @ A3.transpose(0, 2, 1)
            U = F[None] @ V @ F.transpose(0, 2, 1)[None]  # (3, g, 3, 3)
            RU = Rb[None] @ U
            r = np.trace(RU, axis1=2, axis2=3).sum(axis=1)
            q = (v[None] * (U @ v[None, :, :, None])[..., 0]).sum(axis=(1, 2))
            flat = RU.reshape(3, -1)
            S = flat @ RU.transpose(0, 1, 3, 2).reshape(3, -1).T
            S = 0.5 * (S + S.T)
            share = s * r
            if float((v * v).sum()) <= 1e-18 * float(l @ l) or not free.any():
                break  # noise-free at rounding level, or nothing to estimate
            # the step s + S^-1 (q - r) on the free components (S is the derivative of
            # E q - r in s): its fixed point q = r is Foerstner's, unbiased with the hat blocks
            # (S s = q would be biased by their neglected off-diagonal part)
            new = s.copy()
            ff = np.ix_(free, free)
            new[free] = s[free] + np.linalg.solve(S[ff], (q - r)[free])
            if not (np.isfinite(new).all() and (new[free] > 0.25 * s[free]).all()
                    and (new[free] < 4.0 * s[free]).all()):
                # far from the fixed point (a blunder, a poor start): Foerstner's own step,
                # s_k q_k / r_k, which keeps every factor positive and moves it by its own data
                # (the step above can throw a component to its floor, where the significance
                # test would then hold it)
                live = free & (r > 1e-9)
                new = np.where(live, s * q / np.where(live, r, 1.0), s)
            new = np.where(free, np.maximum(new, low), s)
            if not np.isfinite(new).all():
                break
            # converged when no component moves by more than rtol of its value (one at its
            # floor does not move)
            done = bool((np.abs(new - s) <= rtol * np.maximum(new, s)).all())
            s = new
            if done:
                break
        cov = np.zeros((3, 3))
        if free.any():
            cov[np.ix_(free, free)] = 2.0 * np.linalg.inv(S[np.ix_(free, free)])
        sd = np.sqrt(np.abs(np.diag(cov)))
        weak = free & ((s < 2.0 * sd) | (s < 4.0 * low))
        if not weak.any() or not hold:
            return _pair_components(s, cov, free, est_mask, share, total)
        s = np.where(weak, low, s)
        free = free & ~weak
    cov = np.zeros((3, 3))
    if free.any():
        cov[np.ix_(free, free)] = 2.0 * np.linalg.inv(S[np.ix_(free, free)])
    return _pair_components(s, cov, free, est_mask, share, total)


def _pair_components(s: np.ndarray, cov: np.ndarray, free: np.ndarray, estimated: np.ndarray,
                     share: np.ndarray, iterations: int) -> Components:
    """The result of :func:`estimate_pair_components`, with the effective redundancy
    2 s_k^2 / Var(s_k) of each free component (0 for the others)."""
    var = np.diag(cov)
    redundancy = np.where(free & (var > 0), 2.0 * s ** 2 / np.where(var > 0, var, 1.0), 0.0)
    return Components(s, redundancy, cov, estimated, free, share, iterations)


# --- the record in report.json --------------------------------------------------------------------

def records(comp: Components, kind: str, sd: tuple[float, float] = (1.0, 1.0), tau: float = 1.0,
            image: tuple[float, float] | None = None, start: tuple[float, ...] = (),
            method: str = "", pooled_from: str = "") -> list[ComponentsRecord]:
    """The :class:`~postcal.results.records.ComponentsRecord` of variance components (one per row
    where ``comp`` holds a stack (S, C) of the direct method's factors).

    ``kind``: "direct" (one solution's factors; ``tau``: the mean square the snooping keeps,
    which the components of the kept pairs are divided by), "pooled" (factors pooled over the
    strips) or "rigorous" (the variances themselves; ``start``: the starting sd, ``method``:
    the estimator).  ``sd``: the a priori sd (m) of a model coordinate X, Y and Z that the
    factors scale; ``image``: the a priori sd of an image coordinate / focal length and the
    focal length (mm), where the image component is modelled.
    """
    if kind == "rigorous":
        s = comp.factor
        xy, z = float(s[0]), float(s[1])
        return [ComponentsRecord(
            "rigorous", method=method, estimated=comp.estimated_names, held=comp.held_names,
            iterations=comp.iterations, redundancy=dict(zip(COMPONENTS, map(float, comp.redundancy))),
            sd_xy_m=xy, sd_xy_m_sd=comp.sd_of_sd(0, xy), sd_z_m=z, sd_z_m_sd=comp.sd_of_sd(1, z),
            xy=xy / start[0], z=z / start[1],
            image_sd_mm=float(s[2]) * image[1] if image else None,
            image_sd_mm_sd=comp.sd_of_sd(2, float(s[2]) * image[1]) if image else None)]
    if kind == "pooled":
        s2, red = comp.variance, comp.redundancy
        if image is None:
            return [ComponentsRecord(
                "pooled", sd_xy_m=float(np.sqrt(s2[0]) * sd[0]), sd_z_m=float(np.sqrt(s2[1]) * sd[1]),
                xy=float(np.sqrt(s2[0])), z=float(np.sqrt(s2[1])),
                redundancy={"xy": float(red[0]), "z": float(red[1])}, pooled_from=pooled_from)]
        return [ComponentsRecord(
            "pooled", sd_xy_m=float(np.sqrt(s2[0]) * sd[0]), sd_z_m=float(np.sqrt(s2[1]) * sd[1]),
            xy=float(np.sqrt(s2[0])), z=float(np.sqrt(s2[1])),
            image_sd_mm=float(np.sqrt(s2[2]) * image[0] * image[1]),
            estimated=comp.estimated_names,
            redundancy={"xy": float(red[0]), "z": float(red[1]), "image": float(red[2])},
            pooled_from=pooled_from)]
    # direct: the snooping keeps the clean residuals inside +-k, their mean square is tau < 1,
    # so the components of the kept pairs are tau times the variance of the data
    var, var_sd, s, s_sd = comp.precision(tau)
    if comp.cov is not None:  # the components xy, z, image of correlated pairs
        assert image is not None
        names = COMPONENTS
        return [ComponentsRecord(
            "direct", snooping_truncation=tau, xy=float(s[0]), z=float(s[1]),
            sd_xy_m=float(s[0] * sd[0]), sd_z_m=float(s[1] * sd[1]),
            sd_xy_m_sd=float(s_sd[0] * sd[0]), sd_z_m_sd=float(s_sd[1] * sd[1]),
            image_sd_mm=float(s[2] * image[0] * image[1]),
            image_sd_mm_sd=float(s_sd[2] * image[0] * image[1]),
            estimated=comp.estimated_names, held=comp.held_names,
            variance_factor=dict(zip(names, map(float, var))),
            variance_factor_sd=dict(zip(names, map(float, var_sd))),
            redundancy=dict(zip(names, map(float, comp.redundancy))))]
    # sd of one model coordinate: 1/sqrt(2) of a discrepancy's, with its precision; the
    # variance factors s^2 and their sd s^2 sqrt(2/r) (r: partial redundancy)
    scale = np.asarray(sd, dtype=float)
    table = np.column_stack([np.atleast_2d(x) for x in (s, s * scale, s_sd * scale, var, var_sd,
                                                        comp.redundancy)]).tolist()
    return [ComponentsRecord(
        "direct", snooping_truncation=tau, xy=r[0], z=r[1], sd_xy_m=r[2], sd_z_m=r[3],
        sd_xy_m_sd=r[4], sd_z_m_sd=r[5], variance_factor={"xy": r[6], "z": r[7]},
        variance_factor_sd={"xy": r[8], "z": r[9]}, redundancy={"xy": r[10], "z": r[11]})
        for r in table]
