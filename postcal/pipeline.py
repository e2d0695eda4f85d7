"""The direct post-calibration pipeline: geometry -> design -> estimation -> correction.

:func:`solve` takes a validated :class:`~postcal.reading.Block` and a configuration and returns
a :class:`~postcal.results.SolveResult`; it touches no file.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace

import numpy as np

from .adjustment import adjust_block, control_map, iterate, observations, reduce
from .config import Config
from .correction import corrected_table, corrections
from .design import ground_jacobian, pair_design, tie_pairs
from .errors import ComputationError, CongruencyWarning, EstimabilityWarning
from .estimation import (
    Estimate,
    Normals,
    describe_null,
    f_test,
    normals,
    residual_ss,
    select_auto,
    solve_normals,
    weighted_rows,
)
from .geometry import build_geometry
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
        return select_auto(neq.N, rows, f, tol)
    if params == "paper":
        return parameterisation(paper_nine(rows), rows)
    return parameterisation(list(params), rows)


def _parameter_table(est: Estimate, sigma0: float | None, cfg: Config) -> tuple[ParameterResult, ...]:
    """Named results: the chosen parameters, the base ones they leave out, derived pd/ps."""
    names = est.param.names
    undetermined = describe_null(est.null_space, names) if est.null_space.size else []
    out = []
    s0 = sigma0 if sigma0 is not None else np.nan
    for i, name in enumerate(names):
        if est.estimable[i]:
            sd = float(s0 * np.sqrt(est.cofactor[i, i])) if sigma0 is not None else None
            out.append(ParameterResult(name, float(est.values[i]), sd, unit_of(name), "estimated",
                                       _tie_note(name)))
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


def _tie_note(name: str) -> str:
    digits = name[2:]
    if name[:2] in ("pa", "pb", "pd", "ps") and len(digits) > 1:
        return f"rows {', '.join(digits)} tied ({' = '.join(name[:2] + d for d in digits)} assumed)"
    return ""


def _derived(params: list[ParameterResult], est: Estimate, s0: float, have_sd: bool) -> list:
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
    return tuple(float(v) for v in np.sqrt(np.mean(D * D, axis=0)))


def _fit(label: str, rows: _Rows, sel: slice | np.ndarray, cfg: Config, f: float,
         strips: tuple[str, ...] = ()) -> tuple[Solution, Normals]:
    """Direct method: least-squares solution of the pairs selected by ``sel`` (slice or indices)."""
    obs = (slice(3 * sel.start, 3 * sel.stop) if isinstance(sel, slice)
           else (3 * sel[:, None] + np.arange(3)).ravel())
    neq = normals(rows.Aw[obs], rows.lw[obs])
    return _estimate(label, neq, rows, sel, cfg, f, strips, neq.n_obs), neq


def _estimate(label: str, neq: Normals, rows: _Rows, sel: slice | np.ndarray, cfg: Config,
              f: float, strips: tuple[str, ...], n_obs: int) -> Solution:
    """Choose the parameters, solve ``neq`` (either method), and evaluate on the tie pairs ``sel``:
    discrepancy RMS before and after the correction with the estimate."""
    D = rows.D[sel]
    n_pairs = D.shape[0]
    empty = Solution(label, None, (), None, 0, n_obs, n_pairs, _rms(D), _rms(D), strips,
                     "no tie pairs" if n_pairs == 0 else "nothing is estimable")
    if n_pairs == 0:
        return empty
    param = _choose(neq, cfg, f)
    if not param.names:
        return empty
    est = solve_normals(neq, param, f, cfg.estimation.rank_tolerance)
    if not est.estimable.any():
        return replace(empty, message="none of the requested parameters is estimable "
                       f"({', '.join(param.names)})")
    dof = neq.n_obs - est.rank
    sigma0 = float(np.sqrt(residual_ss(neq, est) / dof)) if dof > 0 else None
    table = _parameter_table(est, sigma0, cfg)
    obs = (slice(3 * sel.start, 3 * sel.stop) if isinstance(sel, slice)
           else (3 * sel[:, None] + np.arange(3)).ravel())
    vw = (rows.lw[obs] - rows.Aw[obs] @ est.base_values).reshape(-1, 3)
    return Solution(label, est, table, sigma0, dof, n_obs, n_pairs, _rms(D), _rms(vw * rows.sd),
                    strips)


def _congruency(strip_ids: np.ndarray, strip_neq: dict[int, Normals], cfg: Config,
                f: float) -> Congruency:
    """F tests: one common set for all strips, and each strip against the rest."""
    tol, alpha = cfg.estimation.rank_tolerance, cfg.estimation.alpha
    total = sum(strip_neq.values(), start=Normals(0, 0, 0.0, 0)) if strip_neq else None
    if total is None or total.n_obs == 0:
        none = f_test(0, 0, 0, 0, alpha)
        return Congruency((), (), {}, none, {}, (), none, tuple(strip_ids))
    common = _choose(total, cfg, f)
    k = len(common.names)
    tested, excluded, fits = [], {}, {}
    for s, neq in strip_neq.items():
        est = solve_normals(neq, common, f, tol)
        if neq.n_obs == 0 or est.rank < k or neq.n_obs <= k:
            excluded[strip_ids[s]] = "cannot determine the common parameter set on its own"
            continue
        tested.append(s)
        fits[s] = (residual_ss(neq, est), neq.n_obs - k)
    overall, tests = _strip_tests(tested, strip_neq, fits, common, f, cfg)
    per_strip = {strip_ids[s]: t for s, t in tests.items()}
    # backward elimination: drop the least congruent strip until the rest pass together
    current, rejected, final = list(tested), [], overall
    while final.passed is False and len(current) > 2:
        worst = min(current, key=lambda s: tests[s].p_value if tests[s].p_value is not None else 1)
        current.remove(worst)
        rejected.append(strip_ids[worst])
        final, tests = _strip_tests(current, strip_neq, fits, common, f, cfg)
    if cfg.estimation.block_from == "all" or final.passed is False:
        used = tuple(strip_ids)
        if final.passed is False:
            warnings.warn("the strips are not congruent and no subset of them is: block-wide "
                          "from all strips", CongruencyWarning, stacklevel=3)
    else:
        used = tuple(s for s in strip_ids if s not in rejected)
    return Congruency(common.names, tuple(strip_ids[s] for s in tested), excluded, overall,
                      per_strip, tuple(rejected), final, used)


def _strip_tests(tested: list[int], strip_neq: dict[int, Normals], fits: dict, common, f: float,
                 cfg: Config):
    """Overall F test of one common set for ``tested`` strips, and each one against the rest."""
    tol, alpha = cfg.estimation.rank_tolerance, cfg.estimation.alpha
    k = len(common.names)
    if not tested:
        return f_test(0, 0, 0, 0, alpha), {}
    used_neq = sum((strip_neq[s] for s in tested), start=Normals(0, 0, 0.0, 0))
    omega_c = residual_ss(used_neq, solve_normals(used_neq, common, f, tol))
    omega_s = sum(fits[s][0] for s in tested)
    dof_s = sum(fits[s][1] for s in tested)
    overall = f_test(omega_c, omega_s, (len(tested) - 1) * k, dof_s, alpha)
    per_strip = {}
    for s in tested:
        rest = used_neq - strip_neq[s]
        omega_r = residual_ss(rest, solve_normals(rest, common, f, tol))
        o_s, d_s = fits[s]
        per_strip[s] = f_test(omega_c, o_s + omega_r, k, d_s + rest.n_obs - k, alpha)
    return overall, per_strip


def _rows(block: Block, geom, cfg: Config) -> tuple[_Rows, np.ndarray, object]:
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
    sd = np.array([cfg.estimation.sd_xy, cfg.estimation.sd_xy, cfg.estimation.sd_z])
    Aw, lw = weighted_rows(A, D, sd)
    del A
    strip_b = block.model_strip[block.row_model[pairs.row_b]]
    return _Rows(Aw, lw, D, sd, pairs.strip, strip_b, pairs.same_strip, bounds), J, pairs


METHODS = ("direct", "rigorous")


class _Direct:
    """Normal equations of the paper's method: the tie-pair discrepancies fitted directly."""

    def __init__(self, rows: _Rows) -> None:
        self.rows = rows

    def strip_normals(self, s: int, part: slice) -> tuple[Normals, int]:
        neq = normals(self.rows.Aw[3 * part.start:3 * part.stop], self.rows.lw[3 * part.start:3 * part.stop])
        return neq, neq.n_obs

    def block_normals(self, used: np.ndarray, pairs: np.ndarray) -> tuple[Normals, int]:
        obs = (3 * pairs[:, None] + np.arange(3)).ravel()
        neq = normals(self.rows.Aw[obs], self.rows.lw[obs])
        return neq, neq.n_obs


class _Rigorous:
    """Normal equations of the self-calibrating independent-model adjustment (model.md s. 5, 7):
    models and points eliminated, the deformation parameters left.  Strip-wise: each strip
    adjusted on its own (its control, or a free datum); block-wide: the whole block with one
    parameter set for the strips in ``used``."""

    def __init__(self, block: Block, control, cfg: Config, J_active: np.ndarray) -> None:
        self.block, self.cfg = block, cfg
        self.ctrl, self.check = control_map(block, control, cfg.adjustment)
        self.J = np.zeros((block.kind.size,) + J_active.shape[1:])
        self.J[block.kind != KIND_PC] = J_active
        self.row_strip = block.model_strip[block.row_model]
        self.before = None  # AdjustResult of the input (plain adjustment)

    def _reduce(self, rows: np.ndarray, apply: np.ndarray | None = None):
        a = self.cfg.adjustment
        obs = observations(self.block.xyz, self.block.row_model, self.block.row_point, rows,
                           self.ctrl, (a.sd_xy, a.sd_z))
        state, red0, it, converged = iterate(obs, None, a.max_iterations, a.tolerance)
        G = self.J[obs.rows]
        if apply is not None:
            G = G * apply[self.row_strip[obs.rows]][:, None, None]
        red = reduce(obs, state, G)
        n_obs = 3 * obs.rows.size + int((obs.ctrl_w > 0).sum())
        return red.normals, n_obs, (obs, state, red0, it, converged)

    def strip_normals(self, s: int, part: slice) -> tuple[Normals, int]:
        neq, n_obs, _ = self._reduce(np.flatnonzero(self.row_strip == s))
        return neq, n_obs

    def block_normals(self, used: np.ndarray, pairs: np.ndarray) -> tuple[Normals, int]:
        neq, n_obs, plain = self._reduce(np.arange(self.block.kind.size), used.astype(float))
        obs, state, red0, it, converged = plain
        self.before = AdjustResult.build(self.block, obs, state, red0, it, converged, self.ctrl,
                                         self.check)
        return neq, n_obs


def solve(block: Block, config: Config, method: str = "direct", control=None) -> SolveResult:
    """Post-calibration of a block: strip-wise, congruency of the strips, block-wide.

    ``method`` "direct" is the paper's (tie-pair discrepancies fitted directly; biased after a
    real block adjustment, model.md section 5); "rigorous" estimates the parameters jointly with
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
        fitter = _Direct(rows) if method == "direct" else _Rigorous(block, control, config, J)
        strips, strip_neq = {}, {}
        for s, sid in enumerate(block.strip_ids):
            part = slice(int(rows.bounds[s]), int(rows.bounds[s + 1]))
            neq, n_obs = fitter.strip_normals(s, part)
            strips[str(sid)] = _estimate(str(sid), neq, rows, part, config, f, (str(sid),), n_obs)
            strip_neq[s] = neq
        cong = _congruency(block.strip_ids, strip_neq, config, f) if block.n_strips > 1 else None
        used = set(cong.used) if cong else set(map(str, block.strip_ids))
        in_used = np.isin(block.strip_ids.astype(str), list(used))
        both = in_used[rows.strip] & in_used[rows.strip_b]
        sel = np.flatnonzero(both & (rows.same if config.estimation.pairs == "same-strip" else True))
        neq, n_obs = fitter.block_normals(in_used, sel)
        block_sol = _estimate("block", neq, rows, sel, config, f,
                              tuple(sorted(used, key=_order(block))), n_obs)
        _warn(block_sol, strips, cong)
        if block_sol.estimate is not None:
            u_model = _correction_parameters(block, block_sol, strips, config)
            corr = corrections(J, u_model, block)
            after = (None if method == "direct" else
                     adjust_block(replace(block, xyz=block.xyz + corr), control, config))
    for w in caught:  # pass them on to the caller, and keep them for the report
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if block_sol.estimate is None:
        raise ComputationError(f"{block.source}: {block_sol.message} block-wide "
                               f"({block_sol.n_pairs} tie pairs); nothing to correct")
    counts = _counts(block, pairs, rows)
    return SolveResult(method, block.source, counts,
                       {"x_node": geom.x_node, "y_nodes": geom.y_nodes.tolist(), "unit": "mm"},
                       strips, cong, block_sol, config.estimation.correct_with, corr,
                       config.to_dict(), tuple(dict.fromkeys(str(w.message) for w in caught)),
                       getattr(fitter, "before", None), after)


def _order(block: Block):
    pos = {str(s): i for i, s in enumerate(block.strip_ids)}
    return lambda sid: pos[sid]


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
    u_block = block_sol.estimate.base_values
    u = np.tile(u_block, (block.n_models, 1))
    if cfg.estimation.correct_with == "strip":
        for s, sid in enumerate(block.strip_ids):
            est = strips[str(sid)].estimate
            if est is not None:
                u[block.model_strip == s] = est.base_values
    return u


def _counts(block: Block, pairs, rows: _Rows) -> dict[str, int]:
    kinds = np.bincount(block.kind, minlength=4)
    return {"rows": int(block.kind.size), "strips": block.n_strips, "models": block.n_models,
            "points": int(block.point_ids.size), "tie": int(kinds[0]), "control": int(kinds[1]),
            "check": int(kinds[2]), "pc": int(kinds[3]),
            "pairs_same_strip": int(rows.same.sum()), "pairs_cross_strip": int((~rows.same).sum()),
            "pc_pairs": pairs.n_pc_pairs, "points_in_one_model": pairs.n_single}
