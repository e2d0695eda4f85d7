"""The result of a post-calibration (``postcal solve``): :class:`SolveResult`, built by
:func:`postcal.fit.solve.solve`.

It carries what the figures need besides the solutions (the tie pairs, their discrepancies
before and after the correction, the model geometry), so that the figure data are computed
from the result after the fit (:func:`postcal.report.figure_data.figure_data`), and what the
computation found unusual as typed :class:`~postcal.results.messages.Diagnostic` records.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.design import TiePairs
from ..core.geometry import Geometry
from .adjust_result import AdjustResult
from .control import ControlTests
from .messages import Diagnostic, Note
from .records import Blunder, ComponentsRecord, Reliability, SolverRecord
from .solution import Congruency, Solution

__all__ = ["SolveResult"]


@dataclass(frozen=True)
class SolveResult:
    """Everything ``postcal solve`` found for one block."""

    method: str  # "direct" or "rigorous"
    source: str  # block file
    counts: dict[str, int]  # rows, models, strips, points, pairs ...
    p_nodes: dict[str, object]  # x_node (mm), y_nodes (mm)
    strips: dict[str, Solution]
    congruency: Congruency | None
    block: Solution
    correct_with: str  # "block" or "strip"
    corrections: np.ndarray = field(repr=False)  # (n, 3) correction added to every row, m
    geometry: Geometry = field(repr=False)  # the model frames of the block
    tie_pairs: TiePairs = field(repr=False)  # the tie pairs, in the order of the discrepancies
    discrepancies: np.ndarray = field(repr=False)  # (p, 3) of the tie pairs before the correction, m
    # (p, 3) after the correction (direct), or after the correction and the re-adjustment
    # (rigorous: the numbers the re-adjustment shows), m
    discrepancies_after: np.ndarray = field(repr=False)
    config: dict[str, Any] = field(default_factory=dict)
    diagnostics: tuple[Diagnostic, ...] = ()  # what the solve found unusual, in order, each once
    blunders: tuple[Blunder, ...] = ()  # tie pairs rejected by data snooping, in order of rejection
    reliability: Reliability | None = None  # redundancy numbers and minimal detectable blunders (block-wide)
    adjustment_before: AdjustResult | None = None  # rigorous: plain adjustment of the input
    adjustment_after: AdjustResult | None = None  # rigorous: adjustment of the corrected block
    # per solution ("block", strip ids, "congruency"): the estimated sd (None: sd given)
    variance_components: dict[str, ComponentsRecord] | None = None
    notes: tuple[Note, ...] = ()  # which method ran and why, what control would add
    flights: dict[str, Any] | None = None  # per strip: first and last photo, photos, azimuth (deg)
    solver: SolverRecord | None = None  # rigorous: how the reduced model systems were solved
    control_tests: ControlTests | None = None  # the data snooping of the control (rigorous)
    unconverged: tuple[str, ...] = ()  # adjustments that did not converge (written on request)

    @property
    def warnings(self) -> tuple[str, ...]:
        """The texts of the diagnostics (report.json's ``warnings``)."""
        return tuple(d.text for d in self.diagnostics)

    def to_dict(self, figures: Mapping[str, Any] | None = None,
                words: Mapping[str, str] | None = None) -> dict[str, Any]:
        """The JSON report; ``figures`` the figure data to store in it
        (:func:`postcal.report.figure_data.report_figures`; None: ``figures`` null, what the
        printed summary needs); ``words`` how the notes name settings (None: the library's,
        :data:`postcal.errors.SETTING_WORDS`; the command line gives its flags)."""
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
            "figures": None if figures is None else dict(figures),
            "variance_components": None if self.variance_components is None else
            {k: v.to_dict() for k, v in self.variance_components.items()},
            "config": self.config, "warnings": list(self.warnings),
            "notes": [n.worded(words) for n in self.notes],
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
