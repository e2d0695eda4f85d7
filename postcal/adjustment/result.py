"""The result of an independent-model adjustment: :func:`adjust_result` makes the
:class:`~postcal.results.adjust_result.AdjustResult` (the rows moved by their model's similarity,
residuals, adjusted points, sigma0, control residuals and check-point errors) from a converged
(or stopped) adjustment (docs/method.md section 6).
"""

from __future__ import annotations

import numpy as np

from ..core.block import Block
from ..results.adjust_result import AdjustResult
from ..results.records import as_xyz
from .adjust import Observations, State, transformed_rows
from .normals import Reduced

__all__ = ["adjust_result"]



def adjust_result(block: Block, obs: Observations, state: State, red: Reduced, iterations: int,
                  converged: bool, ctrl: dict[int, tuple[np.ndarray, np.ndarray]],
                  check: dict[int, np.ndarray]) -> AdjustResult:
    """The :class:`~postcal.results.adjust_result.AdjustResult` of the adjustment of ``block`` by the
    rows ``obs`` at ``state`` (``red`` the reduced system there), with the control ``ctrl``
    and the check references ``check`` by block point index (:func:`postcal.adjustment.adjust.
    control_map`)."""
    placed = transformed_rows(block, obs, state)
    res = np.full((block.kind.size, 3), np.nan)
    X = state.X + obs.centre
    res[obs.rows] = X[obs.point] - placed[obs.rows]
    P = block.point_ids.size
    cnt = np.bincount(block.row_point, minlength=P)
    points: np.ndarray = np.column_stack([np.bincount(block.row_point, placed[:, i], P) for i in range(3)])
    points /= np.maximum(cnt, 1)[:, None]
    points[obs.point_ids] = X
    dof = red.normals.n_obs
    s0 = float(np.sqrt(max(red.normals.lPl, 0.0) / dof)) if dof > 0 else None
    ctrl_res = {str(block.point_ids[p]): as_xyz(np.where(np.isnan(sd), np.nan, points[p] - xyz))
                for p, (xyz, sd) in ctrl.items()} if obs.datum == "control" else {}
    errors = {str(block.point_ids[p]): as_xyz(points[p] - xyz) for p, xyz in check.items()}
    counts = {"models": obs.n_models, "points": int(obs.point_ids.size),
              "rows": int(obs.rows.size), "control_points": len(ctrl),
              "check_points": len(check)}
    return AdjustResult(block.source, obs.datum, iterations, converged, s0, dof,
                        dof + 7 * obs.n_models + 3 * int(obs.point_ids.size), counts, placed, res,
                        block.point_ids, points, cnt, ctrl_res, errors)
