"""``postcal adjust``: independent-model block adjustment of a block file."""

from __future__ import annotations

import logging
import warnings

import click
import pandas as pd

from ..actions.solve import points_table
from ..adjustment.plain import adjust_block
from ..core.block import Block
from ..errors import naming
from ..io.block import read_block
from ..io.configfile import read_config
from ..io.control import read_control
from ..io.outputs import OutputPlan
from ..io.writers import write_csv, write_json
from ..report.results import AdjustResult
from .errors import user_errors
from .options import (
    config_opt,
    force_opt,
    quiet_opt,
    setup_logging,
    unconverged_opt,
    verbose_opt,
    verbosity,
)

log = logging.getLogger("postcal")


@click.command("adjust", short_help="Independent-model block adjustment.")
@click.argument("block", type=click.Path(dir_okay=False, allow_dash=True))
@click.option("--control", "control_path", type=click.Path(dir_okay=False),
              help="control.csv: point, x, y, z and optional sx, sy, sz (m). Without it the "
                   "datum is free (first model held fixed).")
@config_opt
@click.option("-o", "--output", type=click.Path(dir_okay=False, allow_dash=True),
              help="Transformed model coordinates in the block.csv schema, plus residuals "
                   "vx, vy, vz (input of postcal solve); '-' = stdout.")
@click.option("--points", "points_path", type=click.Path(dir_okay=False),
              help="Output: the adjusted points (point, kind, models, x, y, z).")
@click.option("--report", "report_path", type=click.Path(dir_okay=False, allow_dash=True),
              help="Machine-readable report (JSON): sigma0, dof, check-point RMSE, residuals.")
@unconverged_opt
@force_opt
@verbose_opt
@quiet_opt
def adjust_cmd(block: str, control_path: str | None, config_path: str | None, output: str | None,
               points_path: str | None, report_path: str | None, write_unconverged: bool,
               force: bool, verbose: int, quiet: int) -> None:
    """Adjust the independent models of BLOCK ('-' = stdin): a 3-D similarity per model, tie
    points as unknowns, control as weighted observations.

    The summary goes to stdout; when -o or --report is '-' it goes to stderr (not with -q).

    \b
    Examples:
      postcal simulate --config samples/photo/sim.yaml --out sim
      postcal adjust sim/block.csv --control sim/control.csv --config sim/postcal.yaml \\
          -o adjusted.csv --points points.csv --report adjust.json
    """
    setup_logging(verbose, quiet)
    with user_errors():
        plan = OutputPlan([("the block file", block), ("the configuration", config_path),
                           ("the control file", control_path)], force)
        plan.add("-o", output)
        plan.add("--points", points_path)
        plan.add("--report", report_path)
        plan.check()  # every output before any work
        cfg = read_config(config_path)
        data = read_block(block)
        control = read_control(control_path, data) if control_path else None
        if control is None:
            log.warning("no control: free datum (the first model is held fixed)")
        with naming(data.source), warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = adjust_block(data, control, cfg, unconverged=write_unconverged)
        for w in caught:  # the control test's findings, said once
            log.warning("%s", w.message)
        if not result.converged:
            log.warning("the adjustment did not converge in %d iterations: written on request "
                        "(--write-unconverged), marked converged: false in the report",
                        result.iterations)
        with plan:  # outputs appear together at the end, or not at all
            if output is not None:
                write_csv(output, adjusted_table(data, result))
            if points_path is not None:
                write_csv(points_path, points_table(data, result))
            if report_path is not None:
                write_json(report_path, result.to_dict())
    if "-" not in (output, report_path):
        click.echo(result.summary())
    elif verbosity() >= 0:
        click.echo(result.summary(), err=True)


def adjusted_table(block: Block, result: AdjustResult) -> pd.DataFrame:
    """The input rows with transformed x, y, z and the residuals vx, vy, vz (empty: not adjusted)."""
    table: pd.DataFrame = block.table.copy()
    for i, c in enumerate("xyz"):
        table[c] = result.transformed[:, i]
        table["v" + c] = result.residuals[:, i]
    return table
