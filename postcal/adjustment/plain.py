"""The plain independent-model adjustment of a block (``postcal adjust``; docs/method.md
section 6): :func:`adjust_block` selects the control, adjusts, tests the control
(:mod:`postcal.adjustment.control_tests`) and returns the
:class:`~postcal.results.adjust_result.AdjustResult`; it touches no file.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..config import Config, model_sd
from ..core.block import Block, Control
from ..errors import ComputationError
from ..results.adjust_result import AdjustResult
from . import control_tests
from .adjust import control_map
from .geometry_checks import check_models, not_converged
from .result import adjust_result

__all__ = ["adjust_block"]


def adjust_block(block: Block, control: Control | None, config: Config,
                 rows: np.ndarray | None = None, unconverged: bool = False,
                 test_control: bool = True) -> AdjustResult:
    """Plain independent-model adjustment of ``block`` (or of its ``rows``).

    The control is tested (:mod:`postcal.adjustment.control_tests`) and a rejected point left out of the
    datum (``test_control`` False: every control point kept, as the simulator's adjustment).
    Raises ComputationError for a model whose points cannot fix its similarity, and when the
    adjustment does not converge (``unconverged``: return it anyway).

    Returns an :class:`~postcal.results.adjust_result.AdjustResult` with the transformed model
    coordinates of every row, residuals, adjusted points, sigma0, the check-point RMSE and what
    the datum check and the control test found (``diagnostics``; no warning is issued).
    """
    settings = config.adjustment
    ctrl, check, found = control_map(block, control, settings)
    rows = np.arange(block.kind.size) if rows is None else rows
    check_models(block, rows, np.fromiter(ctrl, dtype=int, count=len(ctrl)))
    fit = control_tests.plain_fit(block, rows, model_sd(config), settings.max_iterations,
                                  settings.convergence)
    tests = None
    if ctrl and control is not None and config.estimation.snooping and test_control:
        ctrl, tests, f = control_tests.snoop_control(fit, ctrl, block, control.source,
                                                     config.estimation.snooping_alpha, "plain")
    else:
        f = fit(ctrl)
    if not f.converged and not unconverged:
        raise ComputationError.with_settings(f"{block.source}: " + not_converged(
            "the adjustment", f.iterations, block, f.obs, f.state, f.stalled) + ": nothing written; "
            "check these models (and the control), or write it anyway with {unconverged}")
    result = adjust_result(block, f.obs, f.state, f.red, f.iterations, f.converged, ctrl, check)
    return replace(result, control_tests=tests,
                   diagnostics=found + (() if tests is None else tests.diagnostics))
