"""The jobs on a block: :func:`solve` (the post-calibration) and :func:`adjust_block` (the plain
independent-model adjustment); neither touches a file.

:func:`solve` takes a validated :class:`~postcal.core.block.Block` and a configuration and
returns a :class:`~postcal.report.results.SolveResult`.  It builds the geometry and the whitened
tie-pair rows, lets a fitter (:mod:`postcal.fit`: ``rigorous``, the default, or the paper's
``direct``) make the normal equations of every strip and of the block, chooses and solves the
parameters the same way for both (:mod:`postcal.fit.selection`), tests the strips' congruency
and the solutions (:mod:`postcal.fit.statistics`), and corrects the block
(:mod:`postcal.core.correction`).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..adjustment.geometry_checks import check_models, not_converged
from ..config import Config, model_sd, require_focal_length
from ..core.block import KIND_CONTROL, Block, Control
from ..core.correction import corrected_table, corrections
from ..core.design import TiePairs, junctions
from ..core.geometry import Geometry, build_geometry, describe_flights, flight_directions
from ..core.records import GlobalTest, Status
from ..errors import (
    BlunderWarning,
    ComputationError,
    CongruencyWarning,
    CorrelationWarning,
    DataWarning,
    EstimabilityWarning,
    PostcalWarning,
)
from ..linalg.factors import recording
from ..report.results import AdjustResult, Congruency, Solution, SolveResult
from ..stats.normals import residual_ss
from .direct import Direct
from .fitter import Diagnostics, Fit, Fitter, Rows, tie_rows
from .selection import Setup, choose, parameter_table, with_leakage
from .stacked import estimate_fits
from .statistics import congruency, global_test, truncation, variance_estimated

__all__ = ["METHODS", "adjust_block", "corrected_table", "solve"]

METHODS = ("direct", "rigorous")


def _rms(D: np.ndarray) -> tuple[float, float, float]:
    if D.size == 0:
        return (0.0, 0.0, 0.0)
    x, y, z = (float(v) for v in np.sqrt(np.mean(D * D, axis=0)))
    return (x, y, z)


def _estimate(label: str, fit: Fit, rows: Rows, setup: Setup, strips: tuple[str, ...],
              truncation: float = 1.0) -> Solution:
    """Choose the parameters, solve ``fit.normals`` (either method), and evaluate on the tie
    pairs ``fit.pairs``: discrepancy RMS before and after the correction with the estimate.
    ``truncation``: the expected Omega/dof of clean data after the data snooping (see
    :func:`~postcal.fit.statistics.global_test`)."""
    neq, sel, n_obs, cfg = fit.normals, fit.pairs, fit.n_obs, setup.config
    D = rows.D[sel]
    n_pairs = D.shape[0]
    empty = Solution(label, None, (), None, 0, n_obs, n_pairs, _rms(D), _rms(D), strips,
                     "no tie pairs" if n_pairs == 0 else "nothing is estimable")
    if n_pairs == 0:
        return empty
    param = fit.param if fit.param is not None else choose(neq, setup)
    if not param.names:
        return empty
    est = setup.solve(neq, param)
    if not est.estimable.any():
        return replace(empty, message="none of the requested parameters is estimable "
                       f"({', '.join(param.names)})")
    dof = neq.n_obs - est.rank
    omega = residual_ss(neq, est)
    sigma0 = float(np.sqrt(omega / dof)) if dof > 0 else None
    table = with_leakage(parameter_table(est, sigma0, cfg, dof), est, neq.N, cfg)
    obs = (3 * sel[:, None] + np.arange(3)).ravel()
    vw = (rows.lw[obs] - rows.Aw[obs] @ est.base_values).reshape(-1, 3)
    estimated = variance_estimated(cfg) or rows.image_estimated
    return Solution(label, est, table, sigma0, dof, n_obs, n_pairs, _rms(D),
                    _rms(rows.unwhiten(sel, vw)), strips,
                    global_test=global_test(omega, dof, cfg.estimation.alpha, estimated,
                                            truncation))


@dataclass(frozen=True)
class _Solved:
    """The solutions of :func:`solve` before the correction is applied."""

    strips: dict[str, Solution]
    congruency: Congruency | None
    block: Solution
    pairs: np.ndarray  # the tie pairs of the block-wide solution


def _make_fitter(method: str, block: Block, control: Control | None, geom: Geometry,
                 J: np.ndarray, rows: Rows, pairs: TiePairs, setup: Setup) -> Fitter:
    if method == "direct":
        return Direct(rows, pairs, block, setup)
    from .rigorous import Rigorous  # the adjustment is imported only where it runs

    return Rigorous(block, control, setup.config, J, geom, rows, pairs)


def _solutions(fitter: Fitter, block: Block, rows: Rows, setup: Setup, tau: float) -> _Solved:
    """Strip-wise solutions, the congruency of the strips, the block-wide solution."""
    config = setup.config
    labels = [str(sid) for sid in block.strip_ids]
    # the direct method solves its strips together; else one after the other
    fits = fitter.strip_fits() if isinstance(fitter, Direct) else None
    if fits is None:
        fits = [fitter.strip_normals(s, rows.strip_slice(s)) for s in range(block.n_strips)]
    solved = estimate_fits(labels, fits, [(lab,) for lab in labels], rows, setup, tau,
                           lambda i: _estimate(labels[i], fits[i], rows, setup, (labels[i],), tau))
    strips = dict(zip(labels, solved))
    strip_neq = {s: fit.normals for s, fit in enumerate(fits)}
    # one weighting for all strips where each was weighted by its own components
    cong = (congruency(block.strip_ids, fitter.congruency_normals(strip_neq), setup)
            if block.n_strips > 1 else None)
    used = set(cong.used) if cong else set(map(str, block.strip_ids))
    in_used = np.isin(block.strip_ids.astype(str), list(used))
    both = in_used[rows.strip] & in_used[rows.strip_b]
    sel = np.flatnonzero(both & (rows.same if config.estimation.pairs == "same-strip" else True))
    fit = fitter.block_normals(in_used, sel)
    names = tuple(sorted(used, key=_order(block)))
    block_sol = estimate_fits(["block"], [fit], [names], rows, setup, tau,
                              lambda i: _estimate("block", fit, rows, setup, names, tau))[0]
    if fitter.variance_estimated:
        na = GlobalTest(False, None, reason="the variance components were estimated from these data")
        block_sol = replace(block_sol, global_test=na)
        strips = {k: replace(v, global_test=na) for k, v in strips.items()}
    return _Solved(strips, cong, block_sol, fit.pairs)


def solve(block: Block, config: Config, method: str = "rigorous",
          control: Control | None = None, unconverged: bool = False) -> SolveResult:
    """Post-calibration of a block: strip-wise, congruency of the strips, block-wide.

    ``method`` "direct" is the paper's (tie-pair discrepancies fitted directly; biased after a
    real block adjustment, docs/method.md section 6); "rigorous" estimates the parameters jointly
    with the independent-model adjustment (``control``: a :class:`~postcal.core.block.Control`,
    or None for a free datum) and re-adjusts the corrected block to report check-point RMSE.

    Raises ComputationError when nothing is estimable block-wide, or when an adjustment of the
    rigorous method did not converge (``unconverged``: return it anyway, marked in the result),
    or when a model's points cannot fix its similarity (rigorous, before adjusting).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    geom = build_geometry(block, require_focal_length(config), config.p_field)
    setup = Setup(config, geom.focal_length)
    after: AdjustResult | None = None
    with warnings.catch_warnings(record=True) as caught, recording() as log:
        warnings.simplefilter("always")
        # before adjusting: every model can fix its similarity (points on a line first: they
        # break the relative orientations of the pair covariances; too few after the tie pairs)
        held = np.unique(block.row_point[block.kind == KIND_CONTROL]) if control is not None \
            else None
        if method == "rigorous":
            check_models(block, controlled=held, few=False)
        rows, J, pairs = tie_rows(block, geom, config)
        if method == "rigorous":
            check_models(block, controlled=held)
        fitter = _make_fitter(method, block, control, geom, J, rows, pairs, setup)
        fitter.prepare()
        solved = _solutions(fitter, block, rows, setup, truncation(config, method))
        _warn(solved.block, solved.congruency)
        _warn_statistics(solved.block, fitter.diagnostics(), config)
        if solved.block.estimate is not None:
            u_model = _correction_parameters(block, solved.block, solved.strips, config)
            corr = corrections(J, u_model, block)
            after = fitter.readjust(replace(block, xyz=block.xyz + corr))
    for w in caught:  # pass them on to the caller, and keep them for the report
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if solved.block.estimate is None:
        raise ComputationError(f"{block.source}: {solved.block.message} block-wide "
                               f"({solved.block.n_pairs} tie pairs); nothing to correct")
    D_after = None
    if after is not None:
        # after means after: the discrepancies of the corrected block re-adjusted, the numbers
        # the re-adjustment shows (not the direct model's residuals at the rigorous estimate)
        T = after.transformed
        D_after = T[pairs.row_a] - T[pairs.row_b]
        solved = _with_rms_after(solved, block, rows, D_after)
    flights = flight_directions(block)
    diag = fitter.diagnostics()
    failed = tuple(getattr(fitter, "unconverged", ()))
    if failed and not unconverged:
        more = f"; and {len(failed) - 3} more adjustment(s)" if len(failed) > 3 else ""
        raise ComputationError(f"{block.source}: {'; '.join(failed[:3])}{more}: nothing "
                               "written; check these models (and the control), or write it "
                               "anyway with --write-unconverged")
    return SolveResult(method, block.source, _counts(block, pairs, rows),
                       {"x_node": geom.x_node, "y_nodes": geom.y_nodes.tolist(), "unit": "mm"},
                       solved.strips, solved.congruency, solved.block,
                       config.estimation.correct_with, corr, config.to_dict(),
                       # only postcal's own diagnostics are report data (a numpy warning is a
                       # defect to fix at its source, not a message to the user)
                       tuple(dict.fromkeys(str(w.message) for w in caught
                                           if issubclass(w.category, PostcalWarning))),
                       diag.blunders, diag.reliability, diag.before, after,
                       figure_data(block, geom, pairs, rows, corr, D_after), diag.components,
                       _method_notes(method, control, solved.block) + (describe_flights(flights),),
                       flights, log.record() if method == "rigorous" else None,
                       getattr(fitter, "control_tests", None), failed)


def _with_rms_after(solved: _Solved, block: Block, rows: Rows, D_after: np.ndarray) -> _Solved:
    """The RMS after the correction from the discrepancies of the re-adjusted block."""
    strips = {str(sid): replace(solved.strips[str(sid)], rms_after=_rms(D_after[rows.strip_slice(s)]))
              for s, sid in enumerate(block.strip_ids)}
    return replace(solved, strips=strips,
                   block=replace(solved.block, rms_after=_rms(D_after[solved.pairs])))


def adjust_block(block: Block, control: Control | None, config: Config,
                 rows: np.ndarray | None = None, unconverged: bool = False,
                 test_control: bool = True) -> AdjustResult:
    """Plain independent-model adjustment of ``block`` (or of its ``rows``).

    The control is tested (:mod:`postcal.adjustment.control_tests`) and a rejected point left out of the
    datum (``test_control`` False: every control point kept, as the simulator's adjustment).
    Raises ComputationError for a model whose points cannot fix its similarity, and when the
    adjustment does not converge (``unconverged``: return it anyway).

    Returns an :class:`~postcal.report.results.AdjustResult` with the transformed model coordinates of
    every row, residuals, adjusted points, sigma0 and the check-point RMSE.
    """
    from ..adjustment import control_tests  # the adjustment (and scipy.sparse): not for the direct method
    from ..adjustment.adjust import control_map

    settings = config.adjustment
    ctrl, check = control_map(block, control, settings)
    rows = np.arange(block.kind.size) if rows is None else rows
    check_models(block, rows, np.fromiter(ctrl, dtype=int, count=len(ctrl)))
    fit = control_tests.plain_fit(block, rows, model_sd(config), settings.max_iterations,
                                  settings.tolerance)
    tests = None
    if ctrl and control is not None and config.estimation.snooping and test_control:
        ctrl, tests, f = control_tests.snoop_control(fit, ctrl, block, control.source,
                                                     config.estimation.snooping_alpha, "plain")
    else:
        f = fit(ctrl)
    if not f.converged and not unconverged:
        raise ComputationError(f"{block.source}: " + not_converged(
            "the adjustment", f.iterations, block, f.obs, f.state) + ": nothing written; check "
            "these models (and the control), or write it anyway with --write-unconverged")
    result = AdjustResult.build(block, f.obs, f.state, f.red, f.iterations, f.converged, ctrl,
                                check)
    return replace(result, control_tests=tests)


def _method_notes(method: str, control: Control | None, block_sol: Solution) -> tuple[str, ...]:
    """Which method ran and why; without control, what control would add."""
    if method == "direct":
        return ("method: direct (the paper's fit of the tie-pair discrepancies; right for models "
                "that were not adjusted, biased after a block adjustment)",)
    notes = ["method: rigorous (the parameters estimated with the independent-model adjustment, "
             "unbiased after a block adjustment)"]
    if control is None:
        lost = [p.name for p in block_sol.parameters if p.status is Status.NOT_ESTIMABLE
                and p.name in ("phi1", "kappa1", "phi2", "omega2", "kappa2")
                or p.status is Status.NOT_ESTIMABLE and p.name.startswith("pa")]
        notes.append("datum: free (no --control): the similarity-like part of the deformation "
                     "is not estimable" + (f" ({', '.join(lost)} here)" if lost else "") +
                     "; control at the strip ends (--control control.csv) makes phi2, kappa2 and "
                     "the common x-parallax estimable")
    elif lost := _not_determined(block_sol):
        notes.append(f"with this control, {', '.join(lost)} cannot be determined (held at 0; the "
                     "estimated parameters absorb them, see their notes): height control inside "
                     "the strips, e.g. along the block edges every few models, would determine "
                     "them")
    return tuple(notes)


def _not_determined(block_sol: Solution) -> list[str]:
    """Base parameters (orientation, pa, pb) neither estimated nor part of an estimated tied
    parameter (pb13 covers pb1 and pb3)."""
    est = [p.name for p in block_sol.parameters if p.status.has_value]

    def covered(name: str) -> bool:
        return any(e == name or (e[:2] == name[:2] and e[2:].isdigit() and name[2:] in e[2:])
                   for e in est)

    return [p.name for p in block_sol.parameters if p.status is Status.NOT_ESTIMABLE
            and (p.name in ("phi1", "kappa1", "phi2", "omega2", "kappa2") or p.name[:2] in ("pa", "pb"))
            and not covered(p.name)]


def _order(block: Block) -> Callable[[str], int]:
    pos = {str(s): i for i, s in enumerate(block.strip_ids)}
    return lambda sid: pos[sid]


def _warn_statistics(block_sol: Solution, diag: Diagnostics, cfg: Config) -> None:
    names, C = block_sol.correlations()
    limit = cfg.estimation.correlation_warning
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(C[i, j]) > limit:
                warnings.warn(f"block-wide parameters {names[i]} and {names[j]} are correlated "
                              f"{C[i, j]:+.3f} (above {limit}); read them together",
                              CorrelationWarning, stacklevel=3)
    blunders = diag.blunders
    if blunders:
        warnings.warn(f"data snooping rejected {len(blunders)} tie pair(s) as gross errors "
                      f"(largest |w| {max(b.normalised_residual for b in blunders):.1f}); "
                      "see [[Blunders]]", BlunderWarning, stacklevel=3)
    test = block_sol.global_test
    if test is not None and test.failed:
        warnings.warn(f"global test: sigma0 = {test.sigma0_ratio:.3g} times the a priori sd "
                      f"(chi2 = {test.statistic:.1f}, dof {test.dof}, p = {test.p_value:.3g}); "
                      "the a priori sd of the discrepancies do not fit the data", DataWarning,
                      stacklevel=3)


def _warn(block_sol: Solution, cong: Congruency | None) -> None:
    bad = [p.name for p in block_sol.parameters if p.status is Status.NOT_ESTIMABLE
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


def _counts(block: Block, pairs: TiePairs, rows: Rows) -> dict[str, int]:
    kinds = np.bincount(block.kind, minlength=4)
    return {"rows": int(block.kind.size), "strips": block.n_strips, "models": block.n_models,
            "points": int(block.point_ids.size), "tie": int(kinds[0]), "control": int(kinds[1]),
            "check": int(kinds[2]), "pc": int(kinds[3]),
            "pairs_same_strip": int(rows.same.sum()), "pairs_cross_strip": int((~rows.same).sum()),
            "pc_pairs": pairs.n_pc_pairs, "points_in_one_model": pairs.n_single}


MAX_FIGURE_PAIRS = 20_000
JUNCTION_QUANTITIES = ("DZ3-DZ1", "DX1-DX3", "DY3-DY1", "DY2")


def figure_data(block: Block, geom: Geometry, pairs: TiePairs, rows: Rows, corr: np.ndarray,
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
        return {k: np.round(v, 5) for k, v in vals.items()}  # arrays: binned in the report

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
        "junctions": {"strip": block.strip_ids.astype(str)[j.strip],
                      "model": block.model_ids.astype(str)[j.model_a],
                      "before": quantities(D), "after": quantities(after),
                      "predicted": quantities(D - after), "unit": "m"},
        "pairs": {"x": np.round(pos[:, 0], 2).tolist(), "y": np.round(pos[:, 1], 2).tolist(),
                  "strip": block.strip_ids.astype(str)[block.model_strip[m[pairs.row_a[sample]]]].tolist(),
                  "before": np.round(D[sample], 5).tolist(), "after": np.round(after[sample], 5).tolist(),
                  "total": int(D.shape[0]), "every": step, "unit": "m"},
    }
