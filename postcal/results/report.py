"""report.json read back into typed records: :class:`SolveReport` (``postcal solve``) and
:class:`AdjustmentReport` (``postcal adjust``, and the adjustments before and after the
correction of the rigorous method).

One reader, :meth:`SolveReport.from_dict`, for what the renderers read (the summary, the page,
the figures): a renamed key fails here, once, not in each renderer.  The records keep the
values of the mapping as they are (no conversion: the summary of a saved report prints what the
summary of the solve printed); units as in report.json (angles in rad, p in um, lengths in m).
The mapping itself is checked by :mod:`postcal.io.reportfile` before it is read here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from .control import ControlTests
from .records import Blunder, ComponentsRecord, Reliability, SolutionRecord, SolverRecord
from .solution import FTest

__all__ = ["AdjustmentReport", "CheckPoints", "CongruencyRecord", "Counts", "SolveReport"]

XYZ = Mapping[str, float]  # x, y, z (m)


@dataclass(frozen=True)
class Counts:
    """What the block holds: rows by kind, strips, models, points, tie pairs."""

    rows: int
    strips: int
    models: int
    points: int
    tie: int  # rows by kind
    control: int
    check: int
    pc: int
    pairs_same_strip: int
    pairs_cross_strip: int
    pc_pairs: int  # pairs of projection centres (no deformation: not used)
    points_in_one_model: int

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Counts:
        return cls(d["rows"], d["strips"], d["models"], d["points"], d["tie"], d["control"],
                   d["check"], d["pc"], d["pairs_same_strip"], d["pairs_cross_strip"],
                   d["pc_pairs"], d["points_in_one_model"])


def ftest_from_dict(d: Mapping[str, Any]) -> FTest:
    """An F test as report.json gives it (``congruent`` is its ``passed``)."""
    return FTest(d["F"], d["df1"], d["df2"], d["p_value"], d["alpha"], d["congruent"],
                 d.get("p_adjusted"))


@dataclass(frozen=True)
class CongruencyRecord:
    """The congruency tests of the strips as report.json gives them."""

    parameters: tuple[str, ...]  # the common set tested
    tested: tuple[str, ...]  # strips in the test
    excluded: Mapping[str, str]  # strips left out, with the reason
    overall: FTest
    per_strip: Mapping[str, FTest]
    rejected: tuple[str, ...]  # least congruent first
    final: FTest  # the strips that remain
    used: tuple[str, ...]  # strips of the block-wide solution
    # the multiple-test control: procedure, alpha, controls (what it controls), rounds
    multiple_testing: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CongruencyRecord:
        return cls(tuple(d["parameters"]), tuple(d["strips_tested"]), dict(d["excluded"]),
                   ftest_from_dict(d["overall"]),
                   {k: ftest_from_dict(v) for k, v in d["strips"].items()},
                   tuple(d["rejected"]), ftest_from_dict(d["final"]), tuple(d["strips_used"]),
                   dict(d.get("multiple_testing") or {}))


@dataclass(frozen=True)
class CheckPoints:
    """The check points of an adjustment: RMSE (None: none with a reference), count, errors."""

    rmse: XYZ | None
    count: int
    errors: Mapping[str, list[float]] = field(default_factory=dict)  # X - X_ref per point, m

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CheckPoints:
        return cls(d["rmse"], d["count"], dict(d.get("errors") or {}))


@dataclass(frozen=True)
class AdjustmentReport:
    """An independent-model adjustment as report.json gives it."""

    datum: str  # "control" or "free"
    iterations: int
    converged: bool
    sigma0: float | None
    dof: int
    observations: int
    counts: Mapping[str, int]  # models, points, rows, control_points, check_points
    residual_rms: XYZ | None  # of the model coordinates, m
    check_points: CheckPoints
    control_residuals: Mapping[str, list[float | None]] = field(default_factory=dict)  # m
    positions: Mapping[str, list[float]] = field(default_factory=dict)  # x, y of the points, m
    control_tests: ControlTests | None = None
    source: str = ""  # the block file (postcal adjust's report)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AdjustmentReport:
        t = d.get("control_tests")
        return cls(d["datum"], d["iterations"], d["converged"], d["sigma0"], d["dof"],
                   d["observations"], dict(d["counts"]), d.get("residual_rms"),
                   CheckPoints.from_dict(d["check_points"]), dict(d.get("control_residuals") or {}),
                   dict(d.get("positions") or {}), None if not t else ControlTests.from_dict(t),
                   d.get("source", ""))


@dataclass(frozen=True)
class SolveReport:
    """A report of ``postcal solve`` (report.json) as typed records."""

    method: str  # "direct" or "rigorous"
    source: str  # the block file
    counts: Counts
    x_node: float  # the p field: x of the node (mm)
    y_nodes: tuple[float, ...]  # and y of its rows (mm)
    block: SolutionRecord
    strips: Mapping[str, SolutionRecord]
    congruency: CongruencyRecord | None
    correct_with: str  # "block" or "strip": the parameters of the correction
    max_correction: XYZ  # largest |change| per axis, m
    config: Mapping[str, Any]  # the configuration of the solve, by section
    blunders: tuple[Blunder, ...] = ()
    reliability: Reliability | None = None
    variance_components: Mapping[str, ComponentsRecord] | None = None
    warnings: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    solver: SolverRecord | None = None
    control_tests: ControlTests | None = None
    unconverged: tuple[str, ...] = ()
    # rigorous: the adjustments before and after the correction
    before: AdjustmentReport | None = None
    after: AdjustmentReport | None = None
    uncorrected_rows: Mapping[str, int] = field(default_factory=dict)  # by reason
    figures: Mapping[str, Any] | None = None  # the figure data (postcal.report.figure_data)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SolveReport:
        adj = d.get("adjustment")
        vc = d.get("variance_components")
        cong = d.get("congruency")
        return cls(
            d["method"], d["source"], Counts.from_dict(d["counts"]), d["p_field"]["x_node"],
            tuple(d["p_field"]["y_nodes"]), SolutionRecord.from_dict(d["block"]),
            {k: SolutionRecord.from_dict(v) for k, v in d["strips"].items()},
            None if cong is None else CongruencyRecord.from_dict(cong),
            d["correction"]["parameters"], d["correction"]["max_abs"], d["config"],
            tuple(Blunder.from_dict(b) for b in d.get("blunders") or ()),
            None if not d.get("reliability") else Reliability.from_dict(d["reliability"]),
            None if vc is None else {k: ComponentsRecord.from_dict(v) for k, v in vc.items()},
            tuple(d["warnings"]), tuple(d.get("notes", ())),
            None if not d.get("solver") else SolverRecord.from_dict(d["solver"]),
            None if not d.get("control_tests") else ControlTests.from_dict(d["control_tests"]),
            tuple(d.get("unconverged") or ()),
            None if adj is None else AdjustmentReport.from_dict(adj["before"]),
            None if adj is None else AdjustmentReport.from_dict(adj["after"]),
            dict(d.get("uncorrected_rows") or {}), d.get("figures"))

    @property
    def angle_unit(self) -> str:
        """The display unit of the angles (display.angle_unit)."""
        unit: str = self.config["display"]["angle_unit"]
        return unit

    @property
    def estimation(self) -> Mapping[str, Any]:
        """The estimation settings of the solve (pairs, snooping, robust, ...)."""
        est: Mapping[str, Any] = self.config["estimation"]
        return est
