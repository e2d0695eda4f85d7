"""``postcal adjust``: independent-model block adjustment of a block file."""

from __future__ import annotations

import logging

import click

from ..actions import adjust
from ..io.configfile import read_config
from ..io.outputs import OutputPlan
from ..report.text import summary
from .errors import user_errors
from .options import (
    config_opt,
    echo_result,
    force_opt,
    one_stdin,
    quiet_opt,
    setup_logging,
    unconverged_opt,
    verbose_opt,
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
    one_stdin(("BLOCK", block), ("--control", control_path))
    with user_errors():
        plan = OutputPlan([("the block file", block), ("the configuration", config_path),
                           ("the control file", control_path)], force)
        plan.add("-o", output)
        plan.add("--points", points_path)
        plan.add("--report", report_path)
        plan.check()  # every output before any work
        cfg = read_config(config_path)
        adjusted = adjust.run(block, cfg, control_path, unconverged=write_unconverged)
        result = adjusted.result
        for finding in result.diagnostics:  # the datum check's and the control test's, said once
            log.warning("%s", finding.text)
        if not result.converged:
            log.warning("the adjustment did not converge in %d iterations: written on request "
                        "(--write-unconverged), marked converged: false in the report",
                        result.iterations)
        with plan:  # outputs appear together at the end, or not at all
            adjust.write_outputs(adjusted, output, points_path, report_path)
    echo_result(summary(result), [output, points_path, report_path])

