"""The job on a block: :func:`solve` (the post-calibration); it touches no file (the plain
independent-model adjustment is :func:`postcal.adjustment.plain.adjust_block`).

:func:`solve` takes a validated :class:`~postcal.core.block.Block` and a configuration and
returns a :class:`~postcal.results.solve_result.SolveResult`.  It builds the geometry and the
whitened tie-pair rows, lets a fitter (:class:`~postcal.fit.fitter.Fitter`: ``rigorous``, the
default, or the paper's ``direct``) make the normal equations of every strip and of the block,
solves each fit the same way for both (:func:`solution_of`, :func:`postcal.fit.stacked.
stacked_solutions`), tests the strips' congruency and the solutions
(:mod:`postcal.fit.statistics`), corrects the block (:mod:`postcal.core.correction`) and says
what it found unusual as typed diagnostics on the result (:mod:`postcal.fit.findings`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from ..adjustment.geometry_checks import check_models
from ..config import Config, require_focal_length
from ..core.block import KIND_CONTROL, Block, Control
from ..core.correction import corrected_table, corrections, corrections_of
from ..core.design import TiePairs
from ..core.geometry import (
    Geometry,
    build_geometry,
    check_camera,
    describe_flights,
    flight_directions,
)
from ..errors import ComputationError
from ..linalg.factors import recording
from ..results.adjust_result import AdjustResult
from ..results.messages import Note, unique
from ..results.records import GlobalTest
from ..results.solution import Congruency, Solution
from ..results.solve_result import SolveResult
from ..stats.normals import residual_ss
from .direct import Direct
from .findings import method_notes, pair_diagnostics, solution_diagnostics
from .fitter import Fit, Fitter, Rows, tie_rows
from .selection import Setup, choose, parameter_table, with_leakage
from .stacked import stacked_solutions
from .statistics import congruency, global_test, truncation, variance_estimated

__all__ = ["METHODS", "corrected_table", "solution_of", "solve"]

METHODS = ("direct", "rigorous")


def _rms(D: np.ndarray) -> tuple[float, float, float]:
    if D.size == 0:
        return (0.0, 0.0, 0.0)
    x, y, z = (float(v) for v in np.sqrt(np.mean(D * D, axis=0)))
    return (x, y, z)


def solution_of(label: str, fit: Fit, rows: Rows, setup: Setup, strips: tuple[str, ...],
                truncation: float = 1.0) -> Solution:
    """The :class:`~postcal.results.solution.Solution` of one fit: choose the parameters, solve
    ``fit.normals`` (either method), and evaluate on the tie pairs ``fit.pairs``: discrepancy
    RMS before and after the correction with the estimate.  ``truncation``: the expected
    Omega/dof of clean data after the data snooping (see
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
    A, l = rows.design(sel)
    vw = (l - A @ est.base_values).reshape(-1, 3)
    estimated = variance_estimated(cfg) or rows.image_estimated
    return Solution(label, est, table, sigma0, dof, n_obs, n_pairs, _rms(D),
                    _rms(rows.unwhiten(sel, vw)), strips,
                    global_test=global_test(omega, dof, cfg.estimation.alpha, estimated,
                                            truncation))


@dataclass(frozen=True)
class _Solutions:
    """The solutions of :func:`solve` before the correction is applied."""

    strips: dict[str, Solution]
    congruency: Congruency | None
    block: Solution
    pairs: np.ndarray  # the tie pairs of the block-wide solution


def _make_fitter(method: str, block: Block, control: Control | None, geom: Geometry,
                 J: np.ndarray | None, rows: Rows, pairs: TiePairs, setup: Setup,
                 unconverged: bool = False) -> Fitter:
    if method == "direct":
        return Direct(rows, pairs, block, setup)
    from .rigorous import Rigorous  # the adjustment is imported only where it runs

    assert J is not None  # tie_rows makes it for the rigorous method
    return Rigorous(block, control, setup.config, J, geom, rows, pairs, unconverged)


def _strips_then_block(fitter: Fitter, block: Block, rows: Rows, setup: Setup,
                       tau: float) -> _Solutions:
    """Strip-wise solutions, the congruency of the strips, the block-wide solution."""
    config = setup.config
    labels = [str(sid) for sid in block.strip_ids]
    # the strips solved together where the fitter can; else one after the other
    fits = fitter.strip_fits()
    if fits is None:
        fits = [fitter.strip_normals(s, rows.strip_slice(s)) for s in range(block.n_strips)]
    strip_sols = stacked_solutions(
        labels, fits, [(lab,) for lab in labels], rows, setup, tau,
        lambda i: solution_of(labels[i], fits[i], rows, setup, (labels[i],), tau))
    strips = dict(zip(labels, strip_sols))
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
    block_sol = stacked_solutions(["block"], [fit], [names], rows, setup, tau,
                                  lambda i: solution_of("block", fit, rows, setup, names, tau))[0]
    if fitter.variance_estimated:
        na = GlobalTest(False, None, reason="the variance components were estimated from these data")
        block_sol = replace(block_sol, global_test=na)
        strips = {k: replace(v, global_test=na) for k, v in strips.items()}
    return _Solutions(strips, cong, block_sol, fit.pairs)


def solve(block: Block, config: Config, method: str = "rigorous",
          control: Control | None = None, unconverged: bool = False) -> SolveResult:
    """Post-calibration of a block: strip-wise, congruency of the strips, block-wide.

    ``method`` "direct" is the paper's (tie-pair discrepancies fitted directly; biased after a
    real block adjustment, docs/method.md section 6); "rigorous" estimates the parameters jointly
    with the independent-model adjustment (``control``: a :class:`~postcal.core.block.Control`,
    or None for a free datum) and re-adjusts the corrected block to report check-point RMSE.
    What it finds unusual is on the result (``diagnostics``); it issues no warning.

    Raises ComputationError when nothing is estimable block-wide, or when an adjustment of the
    rigorous method did not converge (``unconverged``: return it anyway, marked in the result),
    or when a model's points cannot fix its similarity (rigorous, before adjusting).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    geom = build_geometry(block, require_focal_length(config), config.p_field)
    check_camera(block, geom, config.p_field)  # a focal length the models cannot have
    setup = Setup(config, geom.focal_length)
    after: AdjustResult | None = None
    with recording() as log:
        # before adjusting: every model can fix its similarity (points on a line first: they
        # break the relative orientations of the pair covariances; too few after the tie pairs)
        held = np.unique(block.row_point[block.kind == KIND_CONTROL]) if control is not None \
            else None
        if method == "rigorous":
            check_models(block, controlled=held, few=False, need_ground=True)
        rows, J, pairs = tie_rows(block, geom, config, jacobian=method == "rigorous")
        if method == "rigorous":
            check_models(block, controlled=held)
        fitter = _make_fitter(method, block, control, geom, J, rows, pairs, setup, unconverged)
        fitter.prepare()
        sols = _strips_then_block(fitter, block, rows, setup, truncation(config, method))
        if sols.block.estimate is not None:
            u_model = _correction_parameters(block, sols.block, sols.strips, config)
            corr = (corrections(J, u_model, block) if J is not None
                    else corrections_of(geom, block, config.model.y_convention, u_model))
            after = fitter.readjust(replace(block, xyz=block.xyz + corr))
    if sols.block.estimate is None:
        raise ComputationError(f"{block.source}: {sols.block.message} block-wide "
                               f"({sols.block.n_pairs} tie pairs); nothing to correct")
    if after is not None:
        # after means after: the discrepancies of the corrected block re-adjusted, the numbers
        # the re-adjustment shows (not the direct model's residuals at the rigorous estimate)
        T = after.transformed
        D_after = T[pairs.row_a] - T[pairs.row_b]
        sols = _with_rms_after(sols, block, rows, D_after)
    else:
        D_after = rows.D + corr[pairs.row_a] - corr[pairs.row_b]
    found = fitter.findings()
    if found.unconverged and not unconverged:
        failed = found.unconverged
        n_more = len(failed) - 3
        more = f"; and {n_more} more adjustment{'s' * (n_more != 1)}" if n_more > 0 else ""
        raise ComputationError.with_settings(
            f"{block.source}: {'; '.join(failed[:3])}{more}: nothing written; check these "
            "models (and the control), or write it anyway with {unconverged}")
    blunders = found.blunders
    diagnostics = unique(pair_diagnostics(block, pairs) + found.diagnostics + solution_diagnostics(
        sols.block, sols.congruency, len(blunders),
        max((b.normalised_residual for b in blunders), default=0.0), config))
    flights = flight_directions(block)
    return SolveResult(
        method=method, source=block.source, counts=_counts(block, pairs, rows),
        p_nodes={"x_node": geom.x_node, "y_nodes": geom.y_nodes.tolist(), "unit": "mm"},
        strips=sols.strips, congruency=sols.congruency, block=sols.block,
        correct_with=config.estimation.correct_with, corrections=corr, geometry=geom,
        tie_pairs=pairs, discrepancies=rows.D, discrepancies_after=D_after,
        config=config.to_dict(), diagnostics=diagnostics, blunders=blunders,
        reliability=found.reliability, adjustment_before=found.before, adjustment_after=after,
        variance_components=found.components,
        notes=method_notes(method, control is not None, sols.block) + found.notes
        + (Note("flights", describe_flights(flights)),),
        flights=flights, solver=log.record() if method == "rigorous" else None,
        control_tests=found.control_tests, unconverged=found.unconverged)


def _with_rms_after(sols: _Solutions, block: Block, rows: Rows, D_after: np.ndarray) -> _Solutions:
    """The RMS after the correction from the discrepancies of the re-adjusted block."""
    strips = {str(sid): replace(sols.strips[str(sid)], rms_after=_rms(D_after[rows.strip_slice(s)]))
              for s, sid in enumerate(block.strip_ids)}
    return replace(sols, strips=strips,
                   block=replace(sols.block, rms_after=_rms(D_after[sols.pairs])))


def _order(block: Block) -> Callable[[str], int]:
    pos = {str(s): i for i, s in enumerate(block.strip_ids)}
    return lambda sid: pos[sid]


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
