"""Result objects: frozen dataclasses with named, unit-bearing fields and a ``summary()``.

``to_dict()`` gives the JSON report (angles in rad, p in um, lengths in m); the printed summary is
rendered from that mapping (:mod:`postcal.report.text`), so both always say the same thing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..core.records import (
    Blunder,
    ComponentsRecord,
    GlobalTest,
    Reliability,
    SolverRecord,
    as_xyz,
)
from ..core.records import ParameterResult as ParameterResult  # re-exported (postcal.ParameterResult)
from ..stats.congruency import FTest
from ..stats.normals import Estimate
from .figure_data import compact_figures
from .text import render_adjustment, render_solution, render_text


class ControlTestsRecord(Protocol):
    """What a result needs of the data snooping of the control (the adjustment's
    :class:`~postcal.core.control_records.ControlTests`; a protocol: the report package
    imports nothing of the adjustment)."""

    def with_errors(self, point_ids: np.ndarray, points: np.ndarray) -> ControlTestsRecord: ...

    def to_dict(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class Solution:
    """A least-squares solution of one group of tie pairs (a strip or the block)."""

    label: str  # "block" or the strip id
    estimate: Estimate | None  # None when nothing is estimable
    parameters: tuple[ParameterResult, ...]
    sigma0: float | None  # a posteriori sd of unit weight (None without redundancy)
    dof: int  # degrees of freedom (observations - determined directions)
    n_obs: int  # scalar observations (3 per tie pair)
    n_pairs: int  # tie pairs
    rms_before: tuple[float, float, float]  # discrepancy RMS in X, Y, Z before correction, m
    rms_after: tuple[float, float, float]  # the same after correction (residuals), m
    strips: tuple[str, ...] = ()  # strips whose pairs entered
    message: str = ""  # why there is no estimate
    global_test: GlobalTest | None = None  # chi-square test of sigma0 against the a priori sd (=1)

    def parameter(self, name: str) -> ParameterResult:
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(name)

    @property
    def values(self) -> dict[str, float]:
        """Estimated values by name (rad, um)."""
        return {p.name: p.value for p in self.parameters
                if p.status.has_value and p.value is not None}  # has_value: always a value

    def correlations(self) -> tuple[tuple[str, ...], np.ndarray]:
        """Names and correlation matrix of the estimated (named) parameters."""
        est = self.estimate
        if est is None:
            return (), np.zeros((0, 0))
        if est.estimable.all():  # the rule: no subset to take
            Q, names = est.cofactor, est.param.names
        else:
            keep = np.flatnonzero(est.estimable)
            Q = est.cofactor[np.ix_(keep, keep)]
            names = tuple(est.param.names[i] for i in keep)
        s = np.sqrt(np.diag(Q))
        return names, Q / np.outer(s, s)

    def to_dict(self) -> dict[str, Any]:
        names, C = self.correlations()
        out: dict[str, Any] = {
            "parameters": {p.name: p.to_dict() for p in self.parameters},
            "sigma0": self.sigma0, "dof": self.dof, "observations": self.n_obs,
            "tie_pairs": self.n_pairs,
            "rms_before": dict(zip("xyz", self.rms_before)),
            "rms_after": dict(zip("xyz", self.rms_after)),
            "correlations": {"names": list(names), "matrix": np.round(C, 6).tolist()},
        }
        if self.estimate is not None:
            out["estimability"] = {
                "rank": self.estimate.rank,
                "relative_singular_values": [float(f"{v:.4g}") for v in self.estimate.singular_values],
            }
        if self.global_test is not None:
            out["global_test"] = self.global_test.to_dict()
        if self.strips:
            out["strips"] = list(self.strips)
        if self.message:
            out["message"] = self.message
        return out

    def summary(self) -> str:
        return render_solution(self.label, self.to_dict(), "mgon")


@dataclass(frozen=True)
class Congruency:
    """F tests of one common parameter set against strip-wise sets (same-strip pairs)."""

    parameters: tuple[str, ...]  # the common set tested
    tested: tuple[str, ...]  # strips in the test
    excluded: dict[str, str]  # strips left out, with the reason
    overall: FTest  # all strips share one set
    per_strip: dict[str, FTest]  # each strip against the rest (sharing one set)
    rejected: tuple[str, ...]  # strips rejected, round by round, least congruent first
    final: FTest  # overall test of the strips that remain
    used: tuple[str, ...]  # strips whose pairs enter the block-wide solution
    # the multiple-test control of the per-strip tests: procedure, alpha, what it controls, rounds
    control: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"parameters": list(self.parameters), "strips_tested": list(self.tested),
                "excluded": dict(self.excluded), "overall": self.overall.to_dict(),
                "strips": {k: v.to_dict() for k, v in self.per_strip.items()},
                "rejected": list(self.rejected), "final": self.final.to_dict(),
                "strips_used": list(self.used), "multiple_testing": dict(self.control)}


@dataclass(frozen=True)
class SolveResult:
    """Everything ``postcal solve`` found for one block."""

    method: str  # "direct"
    source: str  # block file
    counts: dict[str, int]  # rows, models, strips, points, pairs ...
    p_nodes: dict[str, object]  # x_node (mm), y_nodes (mm)
    strips: dict[str, Solution]
    congruency: Congruency | None
    block: Solution
    correct_with: str  # "block" or "strip"
    corrections: np.ndarray = field(repr=False)  # (n, 3) correction added to every row, m
    config: dict[str, Any] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    blunders: tuple[Blunder, ...] = ()  # tie pairs rejected by data snooping, in order of rejection
    reliability: Reliability | None = None  # redundancy numbers and minimal detectable blunders (block-wide)
    adjustment_before: AdjustResult | None = None  # rigorous: plain adjustment of the input
    adjustment_after: AdjustResult | None = None  # rigorous: adjustment of the corrected block
    figures: dict[str, Any] | None = None  # data for the figures of postcal report (see report.figure_data)
    # per solution ("block", strip ids, "congruency"): the estimated sd (None: sd given)
    variance_components: dict[str, ComponentsRecord] | None = None
    notes: tuple[str, ...] = ()  # which method ran and why, what control would add
    flights: dict[str, Any] | None = None  # per strip: first and last photo, photos, azimuth (deg)
    solver: SolverRecord | None = None  # rigorous: how the reduced model systems were solved
    control_tests: ControlTestsRecord | None = None  # the data snooping of the control (rigorous)
    unconverged: tuple[str, ...] = ()  # adjustments that did not converge (written on request)

    def to_dict(self, figures: bool = True) -> dict[str, Any]:
        """The JSON report; ``figures`` False leaves out the figure data (``figures`` null: what
        the printed summary needs, without binning every junction of the block)."""
        return {
            "postcal_report": 1, "method": self.method, "source": self.source,
            "counts": dict(self.counts), "p_field": self.p_nodes,
            "block": self.block.to_dict(),
            "strips": {k: v.to_dict() for k, v in self.strips.items()},
            "congruency": self.congruency.to_dict() if self.congruency else None,
            "discrepancies": {"rms_before": dict(zip("xyz", self.block.rms_before)),
                              "rms_after": dict(zip("xyz", self.block.rms_after)),
                              "unit": "m"},
            "correction": {"parameters": self.correct_with,
                           "max_abs": dict(zip("xyz", np.abs(self.corrections).max(axis=0)
                                               .tolist()))},
            "blunders": [b.to_dict() for b in self.blunders],
            "reliability": None if self.reliability is None else self.reliability.to_dict(),
            "figures": compact_figures(self.figures) if figures else None,
            "variance_components": None if self.variance_components is None else
            {k: v.to_dict() for k, v in self.variance_components.items()},
            "config": self.config, "warnings": list(self.warnings), "notes": list(self.notes),
            "flights": self.flights,
            "solver": None if self.solver is None else self.solver.to_dict(),
            "control_tests": self._control_tests(),
            "unconverged": list(self.unconverged),
            **self._adjustments(),
        }

    def _control_tests(self) -> dict[str, Any] | None:
        """The control test, the rejected points with their error after the re-adjustment."""
        t, after = self.control_tests, self.adjustment_after
        if t is None:
            return None
        return (t if after is None else t.with_errors(after.point_ids, after.points)).to_dict()

    def _adjustments(self) -> dict[str, Any]:
        if self.adjustment_before is None or self.adjustment_after is None:
            return {}  # the direct method (the rigorous one gives both)
        before, after = self.adjustment_before.to_dict(), self.adjustment_after.to_dict()
        keep = ("datum", "iterations", "converged", "sigma0", "dof", "observations", "counts",
                "residual_rms", "check_points", "control_residuals", "positions", "control_tests")
        return {"adjustment": {"before": {k: before[k] for k in keep},
                               "after": {k: after[k] for k in keep}},
                "check_points": {"rmse_before": before["check_points"]["rmse"],
                                 "rmse_after": after["check_points"]["rmse"],
                                 "count": after["check_points"]["count"]}}

    def summary(self, full: bool | None = None) -> str:
        """The printed summary: full for small blocks, compact above ``report.COMPACT_STRIPS``
        strips unless ``full``."""
        return render_text(self.to_dict(figures=False), full)


@dataclass(frozen=True)
class AdjustResult:
    """An independent-model block adjustment (``postcal adjust``, or inside the rigorous method)."""

    source: str  # block file
    datum: str  # "control", or "free" (first model held fixed, control not used)
    iterations: int
    converged: bool
    sigma0: float | None  # a posteriori sd of unit weight (model coordinates: config.adjustment sd)
    dof: int  # observations - unknowns
    n_obs: int  # scalar observations (model coordinates and controlled coordinates)
    counts: dict[str, int]  # models, points, rows used, control and check points
    transformed: np.ndarray = field(repr=False)  # (n, 3) every row moved by its model's similarity, m
    residuals: np.ndarray = field(repr=False)  # (n, 3) X_P - S_k(x) per row, m (NaN: row not adjusted)
    point_ids: np.ndarray = field(repr=False)  # (P,) every point of the block
    points: np.ndarray = field(repr=False)  # (P, 3) adjusted coordinates, m
    n_models: np.ndarray = field(repr=False)  # (P,) models holding the point
    control_residuals: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # X - X_ref, m
    check_errors: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # X - X_ref, m
    control_tests: ControlTestsRecord | None = None  # the data snooping of the control (postcal adjust)

    @property
    def check_rmse(self) -> tuple[float, float, float] | None:
        """RMSE of the check points in X, Y, Z (m), None without check points."""
        if not self.check_errors:
            return None
        e = np.array(list(self.check_errors.values()))
        return as_xyz(np.sqrt(np.mean(e * e, axis=0)))

    def to_dict(self) -> dict[str, Any]:
        rmse = self.check_rmse
        used = self.residuals[np.isfinite(self.residuals[:, 0])]
        return {
            "postcal_report": 1, "method": "adjust", "source": self.source, "datum": self.datum,
            "iterations": self.iterations, "converged": self.converged, "sigma0": self.sigma0,
            "dof": self.dof, "observations": self.n_obs, "counts": dict(self.counts),
            "residual_rms": dict(zip("xyz", np.sqrt(np.mean(used * used, axis=0)).tolist()))
            if used.size else None,
            "check_points": {"rmse": dict(zip("xyz", rmse)) if rmse else None,
                             "count": len(self.check_errors),
                             "errors": {k: list(v) for k, v in self.check_errors.items()}},
            "control_residuals": {k: [None if np.isnan(x) else x for x in v]
                                  for k, v in self.control_residuals.items()},
            "positions": self._positions(),
            "control_tests": None if self.control_tests is None else
            self.control_tests.with_errors(self.point_ids, self.points).to_dict(),
        }

    def _positions(self) -> dict[str, list[float]]:
        """Adjusted x, y of the control and check points (for the residual plots)."""
        index = {p: i for i, p in enumerate(self.point_ids)}
        names = list(self.check_errors) + list(self.control_residuals)
        return {n: np.round(self.points[index[n], :2], 3).tolist() for n in names if n in index}

    def summary(self) -> str:
        return render_adjustment(self.to_dict())
