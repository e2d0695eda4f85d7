"""The adjust action (``postcal adjust``): read a block (and its control), adjust its
independent models, write the transformed models, the adjusted points and the report.

:func:`run` reads and adjusts (:func:`postcal.adjustment.plain.adjust_block`; the diagnostics of the
datum check and the control test are on the result, to be said once by the caller); :func:`write_outputs`
writes what was asked for, in the caller's output plan.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import pyarrow as pa

from ..adjustment.plain import adjust_block
from ..config import Config
from ..core.block import Block
from ..core.table import with_column
from ..errors import naming
from ..io.block import read_block
from ..io.control import read_control
from ..io.writers import write_csv, write_json
from ..results.adjust_result import AdjustResult
from .solve import PathLike, Source, points_table

log = logging.getLogger("postcal")


@dataclass(frozen=True)
class Adjusted:
    """An adjusted block."""

    block: Block
    result: AdjustResult  # its diagnostics: the datum check and the control test, in order


def run(block: Source, cfg: Config, control: PathLike | None = None,
        unconverged: bool = False) -> Adjusted:
    """Read ``block`` (and ``control``; without it the datum is free, said as a warning before
    the work) and adjust it.  Errors of the computation name the block file; an adjustment that
    did not converge is one (``unconverged``: adjusted anyway, marked in the report)."""
    data = read_block(block)
    ctrl = read_control(control, data) if control else None
    if ctrl is None:
        log.warning("no control: free datum (the first model is held fixed)")
    with naming(data.source):
        result = adjust_block(data, ctrl, cfg, unconverged=unconverged)
    return Adjusted(data, result)


def adjusted_table(block: Block, result: AdjustResult) -> pa.Table:
    """The input rows with transformed x, y, z and the residuals vx, vy, vz (empty: not adjusted)."""
    table = block.table
    for i, c in enumerate("xyz"):
        table = with_column(table, c, result.transformed[:, i])
        table = with_column(table, "v" + c, result.residuals[:, i])
    return table


def write_outputs(adjusted: Adjusted, output: PathLike | None = None,
                  points: PathLike | None = None, report: PathLike | None = None) -> None:
    """Write the outputs asked for, in this order: the transformed models (``-o``), the
    adjusted points, the JSON report."""
    if output is not None:
        write_csv(output, adjusted_table(adjusted.block, adjusted.result))
    if points is not None:
        write_csv(points, points_table(adjusted.block, adjusted.result))
    if report is not None:
        write_json(report, adjusted.result.to_dict())
