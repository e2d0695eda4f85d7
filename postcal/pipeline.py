"""The direct post-calibration pipeline: geometry -> design -> estimation -> correction.

:func:`solve` takes a validated :class:`~postcal.reading.Block` and a configuration and returns
a :class:`~postcal.results.SolveResult`; it touches no file.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from . import variance
from .adjustment import (
    COMPONENTS,
    Components,
    Control,
    Observations,
    Reduced,
    State,
    control_map,
    iterate,
    observations,
)
from .config import ANGLE_UNITS, START_IMAGE_SD, Config, model_sd
from .correction import corrected_table, corrections
from .design import TiePairs, ground_jacobian, junctions, pair_design, tie_pairs
from .errors import (
    BlunderWarning,
    ComputationError,
    CongruencyWarning,
    CorrelationWarning,
    DataWarning,
    EstimabilityWarning,
    PostcalWarning,
)
from .estimation import (
    BETA0,
    MULTIPLE_TESTS,
    Estimate,
    FTest,
    Normals,
    Snooping,
    StackedNormals,
    VarianceComponents,
    baarda_delta0,
    chi2_two_sided,
    describe_null,
    f_sf,
    f_test,
    minimal_detectable_blunder,
    normals,
    residual_ss,
    robust_weights,
    select_auto,
    sidak_level,
    snoop,
    snooping_truncation,
    solve_normals,
    stacked_rank,
    t_critical,
)
from .estimation import estimate_components as pair_components
from .geometry import Geometry, build_geometry, describe_flights, flight_directions
from .parameters import (
    Parameterisation,
    base_names,
    named_column,
    paper_nine,
    parameterisation,
    unit_of,
)
from .reading import KIND_PC, Block
from .results import AdjustResult, Congruency, ParameterResult, Solution, SolveResult
from .stochastic import exact_covariances, image_noise

__all__ = ["solve", "corrected_table"]


@dataclass(frozen=True)
class _Rows:
    """Whitened observation rows of the tie pairs (3 per pair), grouped: the same-strip pairs of
    strip 0, of strip 1, ..., then the cross-strip pairs, so that each strip is one slice."""

    Aw: np.ndarray  # (3p, K) whitened design in base parameters
    lw: np.ndarray  # (3p,) whitened discrepancies
    D: np.ndarray  # (p, 3) discrepancies, m
    sd: np.ndarray  # (3,) a priori sd of DX, DY, DZ, m (the whitening)
    strip: np.ndarray  # (p,) strip of the earlier model
    strip_b: np.ndarray  # (p,) strip of the later model
    same: np.ndarray  # (p,) same-strip pair
    bounds: np.ndarray  # (S + 1,) pairs of strip s are bounds[s]:bounds[s + 1]


def _choose(neq: Normals, cfg: Config, f: float) -> Parameterisation:
    rows, tol = cfg.p_field.rows, cfg.estimation.rank_tolerance
    params = cfg.estimation.params
    if params == "auto":
        return select_auto(neq.rank_matrix, rows, f, tol)
    if params == "auto-significant":
        return _significant(neq, select_auto(neq.rank_matrix, rows, f, tol), cfg, f)
    if params == "paper":
        return parameterisation(paper_nine(rows), rows)
    return parameterisation(list(params), rows)


def _significant(neq: Normals, param: Parameterisation, cfg: Config, f: float) -> Parameterisation:
    """Backward elimination by t tests: drop the parameter of smallest |t| while it is not
    significant at ``alpha`` (two-sided), re-solving after each removal."""
    tol, alpha = cfg.estimation.rank_tolerance, cfg.estimation.alpha
    names = list(param.names)
    while names:
        param = Parameterisation.of(names, cfg.p_field.rows)
        est = solve_normals(neq, param, f, tol)
        dof = neq.n_obs - est.rank
        if dof <= 0:
            return param
        s0 = np.sqrt(residual_ss(neq, est) / dof)
        t = np.abs(est.values) / np.maximum(s0 * np.sqrt(np.diag(est.cofactor)), 1e-300)
        t[~est.estimable] = np.inf
        worst = int(np.argmin(t))
        if t[worst] >= t_critical(alpha, dof):
            return param
        names.pop(worst)
    return Parameterisation.of(names, cfg.p_field.rows)


def _parameter_table(est: Estimate, sigma0: float | None, cfg: Config,
                     dof: int = 0) -> tuple[ParameterResult, ...]:
    """Named results: the chosen parameters, the base ones they leave out, derived pd/ps."""
    names = est.param.names
    t_crit = t_critical(cfg.estimation.alpha, dof) if dof > 0 else np.inf
    undetermined = describe_null(est.null_space, names) if est.null_space.size else []
    out = []
    s0 = sigma0 if sigma0 is not None else np.nan
    for i, name in enumerate(names):
        if est.estimable[i]:
            sd = float(s0 * np.sqrt(est.cofactor[i, i])) if sigma0 is not None else None
            sig = (bool(abs(est.values[i]) > sd * t_crit) if sd and dof > 0 else None)
            out.append(ParameterResult(name, float(est.values[i]), sd, unit_of(name), "estimated",
                                       _tie_note(name), sig))
        else:
            out.append(ParameterResult(name, None, None, unit_of(name), "not_estimable",
                                       "the data do not determine: " + "; ".join(undetermined)))
    rows = cfg.p_field.rows
    explicit = cfg.estimation.params != "auto"
    for base in base_names(rows):
        if base in names:
            continue
        col = named_column(base, rows)
        carriers = [n for j, n in enumerate(names) if abs(est.param.T[:, j] @ col) > 0]
        if explicit:
            note = (f"enters through {', '.join(carriers)}" if carriers
                    else "not in the parameter list: held at 0")
            out.append(ParameterResult(base, None, None, unit_of(base), "fixed", note))
        else:
            note = (f"not separable: estimated only as {', '.join(carriers)}" if carriers
                    else "not determined by these data: held at 0")
            out.append(ParameterResult(base, None, None, unit_of(base), "not_estimable", note))
    out += _derived(out, est, s0, sigma0 is not None)
    return tuple(out)


# what a parameter of each kind typically amounts to (rad; um): leakages smaller than a fifth of
# the estimate's own typical size per typical size of the missing one are not worth a note
_TYPICAL = {"rad": 1e-4, "um": 5.0}


def _with_leakage(table: tuple[ParameterResult, ...], est: Estimate, N: np.ndarray,
                  cfg: Config) -> tuple[ParameterResult, ...]:
    """Note on every estimate how much of each base parameter held at 0 it absorbs.

    A base parameter b left out (not estimable, or not in the list) is assumed 0; if it is not,
    the estimates move by g b with g = Q T^T N e_b (Q the cofactor of the chosen parameters, N
    the base normal matrix): in a free datum, for example, pa2 then stands for pa2 - pa13.
    """
    rows = cfg.p_field.rows
    unit = cfg.display.angle_unit
    scale = ANGLE_UNITS[unit]
    missing = [p.name for p in table if p.status in ("not_estimable", "fixed")
               and p.name in base_names(rows)]
    if not missing or not est.estimable.any():
        return table
    T = est.param.T
    cols = np.column_stack([named_column(b, rows) for b in missing])
    G = est.cofactor @ (T.T @ N @ cols)  # (k, missing)
    index = {n: i for i, n in enumerate(est.param.names)}
    out = []
    for p in table:
        i = index.get(p.name)
        if p.status != "estimated" or i is None or not est.estimable[i]:
            out.append(p)
            continue
        parts = []
        for j, b in enumerate(missing):
            ub = unit_of(b)
            rel = abs(G[i, j]) * _TYPICAL[ub] / _TYPICAL[p.unit]
            if rel > 0.2:
                g = G[i, j] * (scale if p.unit == "rad" else 1.0) / (scale if ub == "rad" else 1.0)
                shown = unit if p.unit == "rad" else p.unit
                per = unit if ub == "rad" else ub
                parts.append(f"{g:+.2g} {shown} per {per} of {b}")
        if parts:
            note = "absorbs the base parameters held at 0: " + ", ".join(parts)
            p = replace(p, note=f"{p.note}; {note}" if p.note else note)
        out.append(p)
    return tuple(out)


def _tie_note(name: str) -> str:
    digits = name[2:]
    if name[:2] in ("pa", "pb", "pd", "ps") and len(digits) > 1:
        return f"rows {', '.join(digits)} tied ({' = '.join(name[:2] + d for d in digits)} assumed)"
    return ""


def _derived(params: list[ParameterResult], est: Estimate, s0: float, have_sd: bool) -> list[Any]:
    """pd = (pa + pb)/2 and ps = (pa - pb)/2 where both pa and pb of a row set are estimated."""
    names = est.param.names
    done = {p.name for p in params if p.status == "estimated"}
    out = []
    for name in names:
        if not name.startswith("pa") or name not in done or "pb" + name[2:] not in done:
            continue
        i, j = names.index(name), names.index("pb" + name[2:])
        for kind, sign in (("pd", 1.0), ("ps", -1.0)):
            g = np.zeros(len(names))
            g[i], g[j] = 0.5, 0.5 * sign
            sd = float(s0 * np.sqrt(g @ est.cofactor @ g)) if have_sd else None
            out.append(ParameterResult(kind + name[2:], float(g @ est.values), sd, "um",
                                       "estimated", f"derived from {name} and pb{name[2:]}"))
    return out


def _rms(D: np.ndarray) -> tuple[float, float, float]:
    if D.size == 0:
        return (0.0, 0.0, 0.0)
    x, y, z = (float(v) for v in np.sqrt(np.mean(D * D, axis=0)))
    return (x, y, z)


def _estimate(label: str, neq: Normals, rows: _Rows, sel: slice | np.ndarray, cfg: Config,
              f: float, strips: tuple[str, ...], n_obs: int,
              param: Parameterisation | None = None, truncation: float = 1.0) -> Solution:
    """Choose the parameters, solve ``neq`` (either method), and evaluate on the tie pairs ``sel``:
    discrepancy RMS before and after the correction with the estimate.  ``truncation``: the
    expected Omega/dof of clean data after the data snooping (see :func:`_global_test`)."""
    D = rows.D[sel]
    n_pairs = D.shape[0]
    empty = Solution(label, None, (), None, 0, n_obs, n_pairs, _rms(D), _rms(D), strips,
                     "no tie pairs" if n_pairs == 0 else "nothing is estimable")
    if n_pairs == 0:
        return empty
    param = param if param is not None else _choose(neq, cfg, f)
    if not param.names:
        return empty
    est = solve_normals(neq, param, f, cfg.estimation.rank_tolerance)
    if not est.estimable.any():
        return replace(empty, message="none of the requested parameters is estimable "
                       f"({', '.join(param.names)})")
    dof = neq.n_obs - est.rank
    omega = residual_ss(neq, est)
    sigma0 = float(np.sqrt(omega / dof)) if dof > 0 else None
    table = _with_leakage(_parameter_table(est, sigma0, cfg, dof), est, neq.N, cfg)
    obs = (slice(3 * sel.start, 3 * sel.stop) if isinstance(sel, slice)
           else (3 * sel[:, None] + np.arange(3)).ravel())
    vw = (rows.lw[obs] - rows.Aw[obs] @ est.base_values).reshape(-1, 3)
    return Solution(label, est, table, sigma0, dof, n_obs, n_pairs, _rms(D), _rms(vw * rows.sd),
                    strips, global_test=_global_test(omega, dof, cfg.estimation.alpha,
                                                     _variance_estimated(cfg), truncation))


def _truncation(cfg: Config, method: str) -> float:
    """Mean square of the residuals of clean data kept by the snooping of the direct method
    (1 where nothing is snooped or the residuals are not those of the snooped pairs)."""
    est = cfg.estimation
    if method != "direct" or not est.snooping or est.robust != "none":
        return 1.0
    return snooping_truncation(est.snooping_alpha, 3)


def _variance_estimated(cfg: Config) -> bool:
    """True where the sd of the model coordinates are not given (estimated as variance
    components): sigma0 then says nothing about them."""
    return cfg.model.sd_xy is None or cfg.model.sd_z is None


def _global_test(omega: float, dof: int, alpha: float, estimated: bool = False,
                 truncation: float = 1.0) -> dict[str, Any] | None:
    """Two-sided chi-square test of v^T P v against its expectation dof (a priori sd of unit
    weight 1): p = 2 min(P(chi2_dof <= X), P(chi2_dof >= X)) with X = Omega / tau, failed if
    p < alpha (too small a sigma0 fails as well as too large a one).

    tau (``truncation``) is the mean square of the residuals that data snooping keeps of clean
    data (:func:`~postcal.estimation.snooping_truncation`, 0.9954 at snooping_alpha 0.001; 1
    without snooping): the pairs it removes as false alarms are the largest, and on 10^5
    observations the 0.5 % they take from Omega would fail the test of correct sd.

    Not applicable where the variances were estimated (``estimated``): then Omega/dof = 1 by
    construction, and the test is reported as such (``passed`` None), never as failed.
    """
    if dof <= 0:
        return None
    out = {"statistic": float(omega), "dof": int(dof), "sigma0_ratio": float(np.sqrt(omega / dof)),
           "alpha": alpha}
    if estimated:
        return {**out, "p_value": None, "passed": None, "applicable": False,
                "reason": "the variance was estimated: variance components of the model "
                          "coordinates, sigma0 = 1 by construction"}
    p = chi2_two_sided(omega / truncation, dof)
    return {**out, "p_value": p, "passed": bool(p >= alpha), "applicable": True,
            "truncation": truncation}


def _congruency(strip_ids: np.ndarray, strip_neq: dict[int, Normals], cfg: Config,
                f: float) -> Congruency:
    """F tests of congruency: one common set for all strips (overall), and each strip against the
    rest, decided under a multiple-test control so that the error rate holds however many strips
    there are.

    Each strip s is tested against the others sharing one set (:func:`_strip_tests`); the p values
    of the strips tested are adjusted by ``estimation.strip_tests`` (Holm: family-wise error rate
    alpha; fdr: Benjamini-Hochberg, false discovery rate alpha); the strip of smallest p is
    rejected if its adjusted p is below alpha, and the tests are repeated on the strips that
    remain (a step-down: the rejected strip no longer pulls the solution of the rest) until none
    is rejected; at least two strips remain.  Everything runs on the normal equations: the rest is the total minus the
    strip, and the k x k systems of all strips are solved in one batch (O(strips) per round).
    """
    tol, alpha = cfg.estimation.rank_tolerance, cfg.estimation.alpha
    procedure = cfg.estimation.strip_tests
    control: dict[str, Any] = {"procedure": procedure, "alpha": alpha,
               "controls": ("family-wise error rate (Holm step-down)" if procedure == "holm"
                            else "false discovery rate (Benjamini-Hochberg)"),
               "rounds": 0}
    total = sum(strip_neq.values(), start=Normals(0, 0, 0.0, 0)) if strip_neq else None
    if total is None or total.n_obs == 0:
        none = f_test(0, 0, 0, 0, alpha)
        return Congruency((), (), {}, none, {}, (), none, tuple(strip_ids), control)
    common = _choose(total, cfg, f)
    k = len(common.names)
    order = list(strip_neq)
    groups = [strip_neq[s] for s in order]
    stack = StackedNormals.of(groups, common)
    rank = stacked_rank(groups, common, f, tol) if k else np.zeros(len(order), dtype=int)
    ok = (stack.n_obs > k) & (rank >= k)
    excluded = {strip_ids[s]: "cannot determine the common parameter set on its own"
                for s, good in zip(order, ok) if not good}
    tested = [s for s, good in zip(order, ok) if good]
    fits = stack.take(ok)
    omega_s = fits.residual_ss()  # each strip with its own set
    current = np.arange(len(tested))
    tests: dict[int, FTest] = {}
    rejected: list[str] = []
    overall = None
    while True:
        control["rounds"] += 1
        final, round_tests = _strip_tests(fits.take(current), omega_s[current], k, alpha, procedure)
        overall = final if overall is None else overall
        for pos, t in zip(current, round_tests):
            tests[tested[pos]] = t
        p_adj = np.array([t.p_adjusted if t.p_adjusted is not None else 1.0 for t in round_tests])
        # one strip per round, the least congruent: an incongruent strip pulls the solution of
        # the rest of every other strip, which would make clean strips look incongruent with it
        # (with two strips left, each against the other is one and the same test)
        worst = int(np.argmin(p_adj)) if p_adj.size else -1
        if worst < 0 or p_adj[worst] >= alpha or current.size <= 2:
            break
        rejected.append(strip_ids[tested[current[worst]]])
        current = np.delete(current, worst)
    per_strip = {strip_ids[s]: tests[s] for s in tested}
    if cfg.estimation.block_from == "all":
        used = tuple(strip_ids)
    else:
        used = tuple(s for s in strip_ids if s not in rejected)
        if final.passed is False:
            warnings.warn("the strips are not congruent as a whole (overall F test of the "
                          f"remaining strips, p = {final.p_value:.3g}) but no single strip is "
                          f"identified at {control['controls']} {alpha}: block-wide from the "
                          "strips not rejected", CongruencyWarning, stacklevel=3)
    return Congruency(common.names, tuple(strip_ids[s] for s in tested), excluded, overall,
                      per_strip, tuple(rejected), final, used, control)


def _strip_tests(fits: StackedNormals, omega_s: np.ndarray, k: int, alpha: float,
                 procedure: str) -> tuple[FTest, list[FTest]]:
    """One round of congruency tests of the strips stacked in ``fits`` (each determining the k
    common parameters), ``omega_s`` their residual sums with their own sets.

    Overall: F = ((Omega_c - sum Omega_s) / ((S - 1) k)) / (sum Omega_s / sum (n_s - k)).
    Strip s against the rest r (all other strips sharing one set, fitted on total - s):
    F_s = ((Omega_c - Omega_s - Omega_r) / k) / ((Omega_s + Omega_r) / (n_s - k + n_r - k)),
    p_s = P(F(k, df2) > F_s), adjusted over the strips by ``procedure``.
    """
    S = omega_s.size
    if S == 0:
        return f_test(0, 0, 0, 0, alpha), []
    tot = fits.total()
    omega_c = float(tot.residual_ss()[0])
    dof_s = fits.n_obs - k
    overall = f_test(omega_c, float(omega_s.sum()), (S - 1) * k, int(dof_s.sum()), alpha)
    if S < 2 or k == 0:
        return overall, [f_test(0, 0, k, 0, alpha) for _ in range(S)]
    rest = fits.minus(tot)
    omega_r = rest.residual_ss()
    om = omega_s + omega_r
    df2 = dof_s + rest.n_obs - k
    valid = (om > 0) & (df2 > 0)
    F = np.zeros(S)
    F[valid] = np.maximum(omega_c - om[valid], 0.0) / k / (om[valid] / df2[valid])
    p = np.ones(S)
    p[valid] = f_sf(F[valid], k, df2[valid])
    adj = np.ones(S)
    adj[valid] = MULTIPLE_TESTS[procedure](p[valid])
    out = [FTest(float(F[j]), k, int(df2[j]), float(p[j]), alpha, bool(adj[j] >= alpha),
                 float(adj[j])) if valid[j] else f_test(0, 0, k, int(df2[j]), alpha)
           for j in range(S)]
    return overall, out


def _rows(block: Block, geom: Geometry, cfg: Config) -> tuple[_Rows, np.ndarray, TiePairs]:
    pairs = tie_pairs(block)
    S = block.n_strips
    group = np.where(pairs.same_strip, pairs.strip, S)  # cross-strip pairs last
    pairs = pairs.select(np.argsort(group, kind="stable"))
    bounds = np.searchsorted(np.sort(group), np.arange(S + 1))
    active = np.flatnonzero(block.kind != KIND_PC)
    row_pos = np.full(block.kind.size, -1)
    row_pos[active] = np.arange(active.size)
    J = ground_jacobian(geom, block, cfg.model.y_convention, rows=active)
    A, D = pair_design(J, row_pos, pairs, block.xyz)
    # a discrepancy of two independent model coordinates has sqrt(2) times their sd
    sd_xy, sd_z = model_sd(cfg)
    sd = np.sqrt(2.0) * np.array([sd_xy, sd_xy, sd_z])
    A *= (1.0 / sd)[None, :, None]  # whiten in place: no second copy of the design
    Aw = A.reshape(-1, A.shape[2])
    lw = (D / sd[None, :]).reshape(-1)
    strip_b = block.model_strip[block.row_model[pairs.row_b]]
    return _Rows(Aw, lw, D, sd, pairs.strip, strip_b, pairs.same_strip, bounds), J, pairs


METHODS = ("direct", "rigorous")


class _Direct:
    """Normal equations of the paper's method: the tie-pair discrepancies fitted directly, after
    data snooping of the pairs (each strip, then the block with what the strips kept)."""

    pairs: TiePairs  # the tie pairs of the rows (set by the caller)

    def __init__(self, rows: _Rows, block: Block, cfg: Config, f: float) -> None:
        self.rows, self.blk, self.cfg, self.f = rows, block, cfg, f
        self.rejected = np.zeros(rows.D.shape[0], dtype=bool)
        self.tested = np.zeros(rows.D.shape[0], dtype=bool)  # pairs tested in a strip solution
        self.rejected_order: list[int] = []  # rejected pairs, in the order of self.blunders
        self.components: dict[str, dict[str, Any]] = {}  # variance components per solution label
        # per strip: a priori normals of the kept DX, DY rows and of the DZ rows, and the strip's
        # components (what the congruency tests reweight with one pooled set)
        self.split: dict[str, tuple[Normals, Normals, VarianceComponents]] = {}
        self._pool = np.zeros((2, 2))  # sum of s_sc^2 r_sc and of r_sc over the strips in split
        self.blunders: list[dict[str, Any]] = []
        self.reliability: dict[str, Any] | None = None

    def _snooped(self, idx: np.ndarray, label: str, record: bool) -> tuple[Normals, int, np.ndarray]:
        obs = (3 * idx[:, None] + np.arange(3)).ravel()
        Aw, lw = self.rows.Aw[obs], self.rows.lw[obs]
        keep = ~self.rejected[idx]
        self.param = None
        first = normals(Aw[np.repeat(keep, 3)], lw[np.repeat(keep, 3)])
        est = self.cfg.estimation
        param = _choose(first, self.cfg, self.f) if idx.size else None
        if param is None or not param.names:
            return first, first.n_obs, idx[keep]
        if est.robust != "none":
            return self._reweighted(idx, Aw, lw, param, keep, label)
        estimated = _variance_estimated(self.cfg) and keep.sum() * 3 > len(param.names) + 2
        comp = np.tile([0, 0, 1], idx.size) if estimated else None  # DX, DY: xy; DZ: z
        if not est.snooping:
            vc = None
            if estimated:
                rows = np.repeat(keep, 3)
                vc = pair_components(Aw[rows], lw[rows], param, self.f, est.rank_tolerance,
                                     comp[rows], 2)
            return self._weighted(Aw, lw, keep, idx, label, vc)
        # with the sd not given the components are estimated inside the snooping, before the
        # first test and again after rejections: a wrong ratio of the planimetric and height
        # sd would otherwise flag the pairs of the worse-fitting component
        res = snoop(Aw, lw, param, self.f, est.rank_tolerance, est.snooping_alpha, keep,
                    eligible=~self.tested[idx], components=comp, n_components=2,
                    start=self._start() if estimated else None)
        self.tested[idx] = True
        for g, w, v, r in res.rejected:
            self.rejected[idx[g]] = True
            self.rejected_order.append(int(idx[g]))
            self.blunders.append(self._blunder(int(idx[g]), w, v, r, label))
        if record and res.sigma0:
            self.reliability = _reliability(self.rows, idx, res, est.snooping_alpha)
        self.param = param if not res.rejected else None  # still the choice for these normals
        return self._weighted(Aw, lw, res.keep, idx, label, res.components)

    @staticmethod
    def _factor(vc: VarianceComponents | None) -> np.ndarray:
        """Weight factor 1/s_c of the rows DX, DY, DZ (ones without components)."""
        return np.ones(3) if vc is None else 1.0 / vc.factor[[0, 0, 1]]

    def _weighted(self, Aw: np.ndarray, lw: np.ndarray, keep: np.ndarray, idx: np.ndarray, label: str,
                  vc: VarianceComponents | None) -> tuple[Normals, int, np.ndarray]:
        """Normal equations of the kept pairs, reweighted by the variance components of the
        planimetric and height discrepancies where they were estimated (the a priori normals
        kept as N_rank: estimability does not depend on the estimated factors)."""
        rows = np.repeat(keep, 3)
        Aw, lw = Aw[rows], lw[rows]
        if vc is None:
            neq = normals(Aw, lw)
            return neq, neq.n_obs, idx[keep]
        # the snooping keeps the clean residuals inside +-k: their mean square is tau < 1, so the
        # components of the kept pairs are tau times the variance of the data
        tau = _truncation(self.cfg, "direct")
        rep = VarianceComponents(vc.variance / tau, vc.redundancy)
        s, s_sd, v_sd = rep.factor, rep.factor_sd, rep.variance_sd
        sd = self.rows.sd / np.sqrt(2)  # a priori sd of one model coordinate (start values)
        self.components[label] = {
            "snooping_truncation": tau,
            "xy": float(s[0]), "z": float(s[1]),
            # sd of one model coordinate: 1/sqrt(2) of a discrepancy's, with its precision
            "sd_xy_m": float(s[0] * sd[0]), "sd_z_m": float(s[1] * sd[2]),
            "sd_xy_m_sd": float(s_sd[0] * sd[0]), "sd_z_m_sd": float(s_sd[1] * sd[2]),
            # the variance factors s^2 and their sd s^2 sqrt(2/r) (r: partial redundancy)
            "variance_factor": {"xy": float(rep.variance[0]), "z": float(rep.variance[1])},
            "variance_factor_sd": {"xy": float(v_sd[0]), "z": float(v_sd[1])},
            "redundancy": {"xy": float(vc.redundancy[0]), "z": float(vc.redundancy[1])}}
        z = np.tile([False, False, True], lw.size // 3)
        if label != "block":
            self.split[label] = (normals(Aw[~z], lw[~z]), normals(Aw[z], lw[z]), vc)
            self._pool += np.array([vc.variance * vc.redundancy, vc.redundancy])  # running sums
        w = np.tile(self._factor(vc), lw.size // 3)
        neq = replace(normals(Aw * w[:, None], lw * w), N_rank=Aw.T @ Aw)
        return neq, neq.n_obs, idx[keep]

    def _reweighted(self, idx: np.ndarray, Aw: np.ndarray, lw: np.ndarray, param: Parameterisation,
                    keep: np.ndarray, label: str) -> tuple[Normals, int, np.ndarray]:
        """Robust IRLS: pairs whose weight falls below 0.1 are reported as blunders."""
        est = self.cfg.estimation
        w, s0 = robust_weights(Aw, lw, param, self.f, est.rank_tolerance, est.robust, keep)
        wp = w.reshape(-1, 3)
        sw = np.sqrt(w)
        neq = normals(Aw * sw[:, None], lw * sw)
        v = (lw - Aw @ solve_normals(neq, param, self.f, est.rank_tolerance).base_values).reshape(-1, 3)
        for g in np.flatnonzero(keep & (wp.min(axis=1) < 0.1)):
            if not self.rejected[idx[g]]:
                self.rejected[idx[g]] = True
                self.rejected_order.append(int(idx[g]))
                self.blunders.append(self._blunder(int(idx[g]), float(np.abs(v[g]).max() / s0), v[g],
                                                   wp[g], label + f" ({est.robust}: weights)"))
        return neq, int((w > 0).sum()), idx[(wp > 0).all(axis=1)]

    def _blunder(self, pair: int, w: float, v: np.ndarray, r: np.ndarray, label: str) -> dict[str, Any]:
        a, b = self.pairs.row_a[pair], self.pairs.row_b[pair]
        blk = self.blk
        return {"point": str(blk.point_ids[blk.row_point[a]]),
                "models": [str(blk.model_ids[blk.row_model[a]]), str(blk.model_ids[blk.row_model[b]])],
                "residual": (v * self.rows.sd).tolist(), "normalised_residual": w,
                "redundancy": r.tolist(), "found_in": label}

    def _start(self) -> np.ndarray | None:
        """Starting variance factors: pooled from the strips done so far (only the iterations
        needed depend on the start, not the converged components)."""
        return self._pooled()

    def _pooled(self) -> np.ndarray | None:
        """Variance factors pooled over the strip solutions: sum s_sc^2 r_sc / sum r_sc."""
        if not self.split:
            return None
        pooled: np.ndarray = self._pool[0] / np.maximum(self._pool[1], 1e-300)
        return pooled

    def congruency_normals(self, strip_neq: dict[int, Normals]) -> dict[int, Normals]:
        """The strips' normal equations with one weighting for all of them.

        Each strip is weighted by its own variance components in its own solution; an F test
        comparing strips needs one variance model for all, or a strip whose (few) residuals
        happen to be small gets too large a weight and looks incongruent.  The pooled factors are
        those of the strip-wise fits (the alternative hypothesis of the tests):
        s_c^2 = sum_s s_sc^2 r_sc / sum_s r_sc (at convergence v_sc^T P v_sc = s_sc^2 r_sc).
        """
        labels = {s: str(self.blk.strip_ids[s]) for s in strip_neq}
        have = [lab for s, lab in labels.items() if strip_neq[s].n_obs > 0]
        if not have or any(lab not in self.split for lab in have):
            return strip_neq  # sd given (or no components anywhere): the a priori weights
        s2, red = self._pooled(), self._pool[1]
        sd = self.rows.sd / np.sqrt(2)
        self.components["congruency"] = {
            "xy": float(np.sqrt(s2[0])), "z": float(np.sqrt(s2[1])),
            "sd_xy_m": float(np.sqrt(s2[0]) * sd[0]), "sd_z_m": float(np.sqrt(s2[1]) * sd[2]),
            "pooled_from": "the strip-wise solutions",
            "redundancy": {"xy": float(red[0]), "z": float(red[1])}}
        out = dict(strip_neq)
        for s, lab in labels.items():
            if lab in self.split:
                xy, z, _ = self.split[lab]
                w = Normals(xy.N / s2[0] + z.N / s2[1], xy.n / s2[0] + z.n / s2[1],
                            xy.lPl / s2[0] + z.lPl / s2[1], xy.n_obs + z.n_obs)
                out[s] = replace(w, N_rank=xy.N + z.N)
        return out

    def strip_normals(self, s: int, part: slice) -> tuple[Normals, int, np.ndarray]:
        return self._snooped(np.arange(part.start, part.stop), str(self.blk.strip_ids[s]), False)

    def block_normals(self, used: np.ndarray, pairs: np.ndarray) -> tuple[Normals, int, np.ndarray]:
        return self._snooped(pairs, "block", True)


def _reliability(rows: _Rows, idx: np.ndarray, res: Snooping, alpha0: float) -> dict[str, Any]:
    """Redundancy numbers and minimal detectable blunders (m) of the tie pairs of a solution.

    delta0 belongs to the test actually made: the per-row level of the snooping (Sidak over the
    3 rows of a pair, so that delta0 = critical |w| + Phi^-1(1 - beta0)) and beta0 = 0.20.  With
    estimated variance components the sd of a discrepancy is the a priori one times its factor.
    """
    r = res.redundancy.reshape(-1, 3)[res.keep]
    sd = rows.sd if res.components is None else rows.sd * res.components.factor[[0, 0, 1]]
    alpha_row = sidak_level(alpha0, 3)
    delta0 = baarda_delta0(alpha_row, BETA0)
    mdb = minimal_detectable_blunder(r, sd[None, :], res.sigma0, delta0)
    finite = np.where(np.isfinite(mdb), mdb, np.nan)
    out = {"delta0": delta0, "alpha_row": alpha_row, "beta0": BETA0, "critical_w": res.threshold,
           "sigma0": res.sigma0, "pairs": int(r.shape[0]),
           "redundancy": {"mean": float(r.mean()), "min": float(r.min()), "max": float(r.max())},
           "mdb_m": {k: {"median": float(np.nanmedian(finite[:, i])), "max": float(np.nanmax(finite[:, i]))}
                     for i, k in enumerate("xyz")} if r.size else {},
           "undetectable": int((~np.isfinite(mdb)).any(axis=1).sum())}
    if r.shape[0] <= 10_000:  # per pair only where the report stays readable
        out["per_pair"] = {"index": idx[res.keep].tolist(), "redundancy": np.round(r, 4).tolist(),
                           "mdb_m": np.round(np.where(np.isfinite(mdb), mdb, -1), 4).tolist()}
    return out


COMPONENT_MODELS = 250  # models of the sub-block that estimates the variance components


class _Rigorous:
    """Normal equations of the self-calibrating independent-model adjustment (docs/method.md s. 6):
    models and points eliminated, the deformation parameters left.  Strip-wise: each strip
    adjusted on its own (its control, or a free datum); block-wide: the whole block with one
    parameter set for the strips in ``used``."""

    pairs: TiePairs  # the tie pairs of the block (set by the caller)

    def __init__(self, block: Block, control: Control | None, cfg: Config, J_active: np.ndarray,
                 geom: Geometry) -> None:
        self.block, self.cfg = block, cfg
        self.ctrl, self.check = control_map(block, control, cfg.adjustment)
        self.J = np.zeros((block.kind.size,) + J_active.shape[1:])
        self.J[block.kind != KIND_PC] = J_active
        self.row_strip = block.model_strip[block.row_model]
        self.before: AdjustResult | None = None  # AdjustResult of the input (plain adjustment)
        self.excluded = np.zeros(block.kind.size, dtype=bool)  # rows of screened-out blunders
        self.blunders: list[dict[str, Any]] = []
        self.f = geom.focal_length
        self.geom = geom
        self.height = float(np.median(np.abs(geom.h[geom.active]))) if geom.active.any() else 1.0
        image_sd = cfg.camera.image_sd
        self.noise = (None if image_sd == 0 else
                      image_noise(geom, block.row_model, block.n_models, cfg.model.y_convention))
        if self.noise is not None and not self.noise.usable.any():
            self.noise = None  # no model has an overdetermined relative orientation
        sd_xy, sd_z = model_sd(cfg)
        sigma_t = 0.0 if self.noise is None else (image_sd or START_IMAGE_SD) / self.f
        self.comp = Components(sd_xy, sd_z, sigma_t)
        self.components: dict[str, dict[str, Any]] = {}
        self.state: State | None = None  # converged state of the whole block: a warm start (same rows)

    def _observations(self, rows: np.ndarray, comp: Components | None = None,
                      block: Block | None = None) -> Observations:
        comp = comp or self.comp
        xyz = (block or self.block).xyz
        return observations(xyz, self.block.row_model, self.block.row_point, rows, self.ctrl,
                            (comp.sd_xy, comp.sd_z), self.noise, comp.sigma_t)

    def estimate_variance(self) -> None:
        """Variance components of the model coordinates (those whose sd the configuration
        leaves null), block-wide with one parameter set, before the strip solutions."""
        cfg, comp = self.cfg, self.comp
        estimate = (cfg.model.sd_xy is None, cfg.model.sd_z is None,
                    cfg.camera.image_sd is None and self.noise is not None)
        if not any(estimate):
            return
        rows = np.flatnonzero(~self.excluded)
        sub = self._component_rows(rows)
        if sub.size < rows.size:
            rows = sub
        obs = self._observations(rows)
        G = self.J[obs.rows]
        # the linearisation point: the adjustment with the starting components
        state, _, _, _ = iterate(obs, None, self.cfg.adjustment.max_iterations,
                                 self.cfg.adjustment.tolerance, G=G)
        plain = observations(self.block.xyz, self.block.row_model, self.block.row_point, rows,
                             self.ctrl, (1.0, 1.0))
        blocks = exact_covariances(self.geom, self.block.row_model, plain.rows,
                                   cfg.model.y_convention)
        self.comp = variance.estimate(
            plain, state, G, blocks, comp, estimate,
            # noise-free data would drive the sd to zero: 1e-6 of the flying height (1.5 mm at
            # 1,500 m) for a model coordinate, 0.2 um for an image coordinate
            floor=(1e-6 * self.height, 1e-6 * self.height, 2e-4 / self.f))
        if sub.size == int((~self.excluded).sum()):
            self.state = state  # the whole block: a warm start for the block solution
        c = self.comp
        out = {"method": "BIQUE (REML) with the exact covariance of the image noise per model",
               "estimated": list(c.estimated), "held": list(c.held),
               "iterations": c.iterations, "redundancy": dict(zip(COMPONENTS, c.redundancy)),
               "sd_xy_m": c.sd_xy, "sd_xy_m_sd": c.sd_of_sd(0, c.sd_xy),
               "sd_z_m": c.sd_z, "sd_z_m_sd": c.sd_of_sd(1, c.sd_z),
               "xy": c.sd_xy / comp.sd_xy, "z": c.sd_z / comp.sd_z}
        if self.noise is not None:
            out.update(image_sd_mm=c.sigma_t * self.f, image_sd_mm_sd=c.sd_of_sd(2, c.sigma_t * self.f))
        self.components["block"] = out

    def _component_rows(self, rows: np.ndarray) -> np.ndarray:
        """The rows on which the variance components are estimated: the whole block, or for
        large blocks its first strips up to COMPONENT_MODELS models (a sub-block of that size
        has a redundancy of thousands: the components to about 1 %, at a fixed cost)."""
        strip_of_row = self.row_strip[rows]
        models = np.bincount(self.block.model_strip, minlength=self.block.n_strips)
        upto = int(np.searchsorted(np.cumsum(models), COMPONENT_MODELS)) + 1
        sub: np.ndarray = rows[strip_of_row < upto]
        return sub

    def plain(self, block: Block) -> AdjustResult:
        """The plain independent-model adjustment (a similarity per model, independent model
        coordinates with the configured sd, or their starting values) that a user runs before
        and after the correction: the numbers the re-adjustment will show."""
        a = self.cfg.adjustment
        rows = np.flatnonzero(~self.excluded)
        obs = observations(block.xyz, block.row_model, block.row_point, rows, self.ctrl,
                           model_sd(self.cfg))
        warm = None if self.state is None or block is not self.block else replace(self.state, z=None)
        state, red, it, converged = iterate(obs, warm, a.max_iterations, a.tolerance)
        return AdjustResult.build(block, obs, state, red, it, converged, self.ctrl, self.check)

    def screen(self, rows_: _Rows, pairs: TiePairs, f: float) -> None:
        """Blunders first: data snooping (or robust weights) of the tie-pair discrepancies, as in
        the direct method; both model points of a rejected pair leave the adjustment.  (The
        direct fit's parameters are biased after an adjustment, its residuals are not: a gross
        error shows in them all the same.)"""
        est = self.cfg.estimation
        if not est.snooping and est.robust == "none":
            return
        direct = _Direct(rows_, self.block, self.cfg, f)
        direct.pairs = pairs
        for s in range(self.block.n_strips):
            direct.strip_normals(s, slice(int(rows_.bounds[s]), int(rows_.bounds[s + 1])))
        everything = np.flatnonzero(rows_.same if est.pairs == "same-strip" else np.ones_like(rows_.same))
        direct.block_normals(np.ones(self.block.n_strips, dtype=bool), everything)
        bad = self._keep_models_tied(np.flatnonzero(direct.rejected), pairs)
        self.excluded[pairs.row_a[bad]] = True
        self.excluded[pairs.row_b[bad]] = True
        kept = set(bad.tolist())
        for b, pair in zip(direct.blunders, direct.rejected_order):
            note = " (tie-pair screening)" if pair in kept else \
                " (tie-pair screening; kept in the adjustment: its models need the point)"
            self.blunders.append(dict(b, found_in=b["found_in"] + note))

    def _keep_models_tied(self, bad: np.ndarray, pairs: TiePairs) -> np.ndarray:
        """Rejected pairs whose removal leaves every junction of two consecutive models of a
        strip with two shared points besides the projection centre; a pair whose removal
        would leave a junction hinged (the centre and the nadir point lie on one vertical: the
        strip's tail could turn about it) stays in: a gross error is better reported than a
        block that cannot be adjusted."""
        blk = self.block
        same = pairs.same_strip
        ma, mb = blk.row_model[pairs.row_a], blk.row_model[pairs.row_b]
        _, key = np.unique(ma * blk.n_models + mb, return_inverse=True)  # junction of each pair
        full = np.bincount(key[same], minlength=key.max() + 1 if key.size else 1)
        keep = same.copy()
        keep[bad] = False
        left = np.bincount(key[keep], minlength=full.size)
        restore = set()
        for j in np.flatnonzero((left < 2) & (full >= 2)):
            # restore the junction's last rejected pairs first (the weakest evidence)
            mine = [p for p in bad if same[p] and key[p] == j]
            restore.update(mine[::-1][:2 - left[j]])
        return np.array([p for p in bad if p not in restore], dtype=int)

    def _reduce(self, rows: np.ndarray, apply: np.ndarray | None = None
                ) -> tuple[Normals, int, tuple[Observations, State, Reduced, int, bool]]:
        rows = rows[~self.excluded[rows]]
        a = self.cfg.adjustment
        obs = self._observations(rows)
        G = self.J[obs.rows]
        if apply is not None:
            G = G * apply[self.row_strip[obs.rows]][:, None, None]
        # the reduced system at the converged plain adjustment, with the deformation columns;
        # its Omega and redundancy (u = 0) are those of the plain adjustment
        warm = self.state if self.state is not None and self.state.X.shape[0] == \
            obs.point_ids.size and rows.size == int((~self.excluded).sum()) else None
        state, red, it, converged = iterate(obs, warm, a.max_iterations, a.tolerance, G)
        if warm is not None or self.state is None and rows.size == int((~self.excluded).sum()):
            self.state = state
        red0 = red
        n_obs = 3 * obs.rows.size + int((obs.ctrl_w > 0).sum())
        return red.normals, n_obs, (obs, state, red0, it, converged)

    def strip_normals(self, s: int, part: slice) -> tuple[Normals, int, np.ndarray]:
        neq, n_obs, _ = self._reduce(np.flatnonzero(self.row_strip == s))
        return neq, n_obs, np.arange(part.start, part.stop)

    def block_normals(self, used: np.ndarray, pairs: np.ndarray) -> tuple[Normals, int, np.ndarray]:
        neq, n_obs, plain = self._reduce(np.arange(self.block.kind.size), used.astype(float))
        self.before = self.plain(self.block)
        return neq, n_obs, pairs


def solve(block: Block, config: Config, method: str = "rigorous", control: Control | None = None) -> SolveResult:
    """Post-calibration of a block: strip-wise, congruency of the strips, block-wide.

    ``method`` "direct" is the paper's (tie-pair discrepancies fitted directly; biased after a
    real block adjustment, docs/method.md section 6); "rigorous" estimates the parameters jointly with
    the independent-model adjustment (``control``: a :class:`~postcal.adjustment.Control`, or
    None for a free datum) and re-adjusts the corrected block to report check-point RMSE.

    Raises ComputationError when nothing is estimable block-wide.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    geom = build_geometry(block, config)
    f = geom.focal_length
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rows, J, pairs = _rows(block, geom, config)
        fitter = (_Direct(rows, block, config, f) if method == "direct"
                  else _Rigorous(block, control, config, J, geom))
        fitter.pairs = pairs
        if isinstance(fitter, _Rigorous):
            fitter.screen(rows, pairs, f)
            fitter.estimate_variance()
        strips, strip_neq = {}, {}
        for s, sid in enumerate(block.strip_ids):
            part = slice(int(rows.bounds[s]), int(rows.bounds[s + 1]))
            neq, n_obs, kept = fitter.strip_normals(s, part)
            strips[str(sid)] = _estimate(str(sid), neq, rows, kept, config, f, (str(sid),), n_obs,
                                         getattr(fitter, "param", None), _truncation(config, method))
            strip_neq[s] = neq
        if block.n_strips > 1:
            # one weighting for all strips where each was weighted by its own components
            same = getattr(fitter, "congruency_normals", None)
            cong = _congruency(block.strip_ids, same(strip_neq) if same else strip_neq, config, f)
        else:
            cong = None
        used = set(cong.used) if cong else set(map(str, block.strip_ids))
        in_used = np.isin(block.strip_ids.astype(str), list(used))
        both = in_used[rows.strip] & in_used[rows.strip_b]
        sel = np.flatnonzero(both & (rows.same if config.estimation.pairs == "same-strip" else True))
        neq, n_obs, sel = fitter.block_normals(in_used, sel)
        block_sol = _estimate("block", neq, rows, sel, config, f,
                              tuple(sorted(used, key=_order(block))), n_obs,
                              getattr(fitter, "param", None), _truncation(config, method))
        if isinstance(fitter, _Rigorous) and fitter.comp.estimated:
            na = {"applicable": False, "passed": None,
                  "reason": "the variance components were estimated from these data"}
            block_sol = replace(block_sol, global_test=na)
            strips = {k: replace(v, global_test=na) for k, v in strips.items()}
        _warn(block_sol, strips, cong)
        _warn_statistics(block_sol, fitter, config)
        if block_sol.estimate is not None:
            u_model = _correction_parameters(block, block_sol, strips, config)
            corr = corrections(J, u_model, block)
            after = (fitter.plain(replace(block, xyz=block.xyz + corr))
                     if isinstance(fitter, _Rigorous) else None)
    for w in caught:  # pass them on to the caller, and keep them for the report
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if block_sol.estimate is None:
        raise ComputationError(f"{block.source}: {block_sol.message} block-wide "
                               f"({block_sol.n_pairs} tie pairs); nothing to correct")
    D_after = None
    if after is not None:
        # after means after: the discrepancies of the corrected block re-adjusted, the numbers
        # the re-adjustment shows (not the direct model's residuals at the rigorous estimate)
        T = after.transformed
        D_after = T[pairs.row_a] - T[pairs.row_b]
        block_sol = replace(block_sol, rms_after=_rms(D_after[sel]))
        strips = {str(sid): replace(strips[str(sid)], rms_after=_rms(
            D_after[int(rows.bounds[s]):int(rows.bounds[s + 1])]))
            for s, sid in enumerate(block.strip_ids)}
    counts = _counts(block, pairs, rows)
    flights = flight_directions(block)
    figures = figure_data(block, geom, pairs, rows, corr, D_after)
    return SolveResult(method, block.source, counts,
                       {"x_node": geom.x_node, "y_nodes": geom.y_nodes.tolist(), "unit": "mm"},
                       strips, cong, block_sol, config.estimation.correct_with, corr,
                       config.to_dict(),
                       # only postcal's own diagnostics are report data (a numpy warning is a
                       # defect to fix at its source, not a message to the user)
                       tuple(dict.fromkeys(str(w.message) for w in caught
                                           if issubclass(w.category, PostcalWarning))),
                       tuple(getattr(fitter, "blunders", ())), getattr(fitter, "reliability", None),
                       getattr(fitter, "before", None), after, figures,
                       getattr(fitter, "components", None) or None,
                       _method_notes(method, control, block_sol) + (describe_flights(flights),),
                       flights)


def _method_notes(method: str, control: Control | None, block_sol: Solution) -> tuple[str, ...]:
    """Which method ran and why; without control, what control would add."""
    if method == "direct":
        return ("method: direct (the paper's fit of the tie-pair discrepancies; right for models "
                "that were not adjusted, biased after a block adjustment)",)
    notes = ["method: rigorous (the parameters estimated with the independent-model adjustment, "
             "unbiased after a block adjustment)"]
    if control is None:
        lost = [p.name for p in block_sol.parameters if p.status == "not_estimable"
                and p.name in ("phi1", "kappa1", "phi2", "omega2", "kappa2")
                or p.status == "not_estimable" and p.name.startswith("pa")]
        notes.append("datum: free (no --control): the similarity-like part of the deformation "
                     "is not estimable" + (f" ({', '.join(lost)} here)" if lost else "") +
                     "; control at the strip ends (--control control.csv) makes phi2, kappa2 and "
                     "the common x-parallax estimable")
    return tuple(notes)


def _order(block: Block) -> Callable[[str], int]:
    pos = {str(s): i for i, s in enumerate(block.strip_ids)}
    return lambda sid: pos[sid]


def _warn_statistics(block_sol: Solution, fitter: _Direct | _Rigorous, cfg: Config) -> None:
    names, C = block_sol.correlations()
    limit = cfg.estimation.correlation_warning
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(C[i, j]) > limit:
                warnings.warn(f"block-wide parameters {names[i]} and {names[j]} are correlated "
                              f"{C[i, j]:+.3f} (above {limit}); read them together",
                              CorrelationWarning, stacklevel=3)
    blunders = getattr(fitter, "blunders", [])
    if blunders:
        warnings.warn(f"data snooping rejected {len(blunders)} tie pair(s) as gross errors "
                      f"(largest |w| {max(b['normalised_residual'] for b in blunders):.1f}); "
                      "see [[Blunders]]", BlunderWarning, stacklevel=3)
    test = block_sol.global_test
    if test is not None and test.get("applicable", True) and test["passed"] is False:
        warnings.warn(f"global test: sigma0 = {test['sigma0_ratio']:.3g} times the a priori sd "
                      f"(chi2 = {test['statistic']:.1f}, dof {test['dof']}, p = {test['p_value']:.3g}); "
                      "the a priori sd of the discrepancies do not fit the data", DataWarning,
                      stacklevel=3)


def _warn(block_sol: Solution, strips: dict[str, Solution], cong: Congruency | None) -> None:
    bad = [p.name for p in block_sol.parameters if p.status == "not_estimable"
           and block_sol.estimate is not None and p.name in block_sol.estimate.param.names]
    if bad:
        warnings.warn(f"requested parameters not estimable block-wide: {', '.join(bad)}",
                      EstimabilityWarning, stacklevel=3)
    if cong is not None:
        for sid in cong.rejected:
            test = cong.per_strip[sid]
            warnings.warn(f"strip {sid} is not congruent with the rest (F = {test.F:.2f}, "
                          f"p = {test.p_value:.3g}): left out of the block-wide solution",
                          CongruencyWarning, stacklevel=3)


def _correction_parameters(block: Block, block_sol: Solution, strips: dict[str, Solution],
                           cfg: Config) -> np.ndarray:
    """Base parameter vector applied to every model (M, K)."""
    assert block_sol.estimate is not None  # the caller checks that the block was solved
    u_block = block_sol.estimate.base_values
    u = np.tile(u_block, (block.n_models, 1))
    if cfg.estimation.correct_with == "strip":
        for s, sid in enumerate(block.strip_ids):
            est = strips[str(sid)].estimate
            if est is not None:
                u[block.model_strip == s] = est.base_values
    return u


def _counts(block: Block, pairs: TiePairs, rows: _Rows) -> dict[str, int]:
    kinds = np.bincount(block.kind, minlength=4)
    return {"rows": int(block.kind.size), "strips": block.n_strips, "models": block.n_models,
            "points": int(block.point_ids.size), "tie": int(kinds[0]), "control": int(kinds[1]),
            "check": int(kinds[2]), "pc": int(kinds[3]),
            "pairs_same_strip": int(rows.same.sum()), "pairs_cross_strip": int((~rows.same).sum()),
            "pc_pairs": pairs.n_pc_pairs, "points_in_one_model": pairs.n_single}


MAX_FIGURE_PAIRS = 20_000
JUNCTION_QUANTITIES = ("DZ3-DZ1", "DX1-DX3", "DY3-DY1", "DY2")


def figure_data(block: Block, geom: Geometry, pairs: TiePairs, rows: _Rows, corr: np.ndarray,
                D_after: np.ndarray | None = None) -> dict[str, Any]:
    """What the figures of ``postcal report`` need, so that they can be drawn from the JSON
    report alone: the paper's junction quantities (model frame of the earlier model) before and
    after the correction and as predicted by the parameters, a sample of the tie-pair
    discrepancies with their positions, and a nominal model geometry (m, mm)."""
    D = rows.D
    # after the correction (direct), or after correction and re-adjustment (rigorous)
    after = D + corr[pairs.row_a] - corr[pairs.row_b] if D_after is None else D_after
    j = junctions(block, geom, pairs)
    Ra = geom.R[j.model_a]

    def quantities(V: np.ndarray) -> dict[str, list[float]]:
        top, mid, bot = (np.einsum("nji,nj->ni", Ra, V[k]) for k in (j.top, j.middle, j.bottom))
        vals = {"DZ3-DZ1": bot[:, 2] - top[:, 2], "DX1-DX3": top[:, 0] - bot[:, 0],
                "DY3-DY1": bot[:, 1] - top[:, 1], "DY2": mid[:, 1]}
        return {k: np.round(v, 5).tolist() for k, v in vals.items()}

    step = max(1, int(np.ceil(D.shape[0] / MAX_FIGURE_PAIRS)))
    sample = np.arange(0, D.shape[0], step)
    pos = (block.xyz[pairs.row_a[sample]] + block.xyz[pairs.row_b[sample]]) / 2
    active = geom.active
    m = block.row_model
    return {
        "geometry": {"base": float(np.median(geom.base)),
                     "height": float(np.median(geom.h[active])) if active.any() else None,
                     "focal_length": geom.focal_length, "x_node": geom.x_node,
                     "y_nodes": geom.y_nodes.tolist(), "unit": "m, mm"},
        "junctions": {"strip": [str(block.strip_ids[s]) for s in j.strip],
                      "model": [str(block.model_ids[k]) for k in j.model_a],
                      "before": quantities(D), "after": quantities(after),
                      "predicted": quantities(D - after), "unit": "m"},
        "pairs": {"x": np.round(pos[:, 0], 2).tolist(), "y": np.round(pos[:, 1], 2).tolist(),
                  "strip": [str(block.strip_ids[block.model_strip[m[r]]]) for r in pairs.row_a[sample]],
                  "before": np.round(D[sample], 5).tolist(), "after": np.round(after[sample], 5).tolist(),
                  "total": int(D.shape[0]), "every": step, "unit": "m"},
    }
