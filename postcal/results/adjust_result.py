"""The result of an independent-model adjustment (``postcal adjust``, and the adjustments
before and after the correction of the rigorous method): :class:`AdjustResult`, built by
:func:`postcal.adjustment.result.adjust_result`, rendered by
:func:`postcal.report.text.render_adjustment`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .control import ControlTests
from .messages import Diagnostic
from .records import as_xyz

__all__ = ["AdjustResult"]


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
    control_tests: ControlTests | None = None  # the data snooping of the control (postcal adjust)
    # what the adjustment found unusual (the datum of the control, the control test), in order
    diagnostics: tuple[Diagnostic, ...] = ()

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
