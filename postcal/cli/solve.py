"""``postcal solve``: post-calibration of a block (direct or rigorous), corrected coordinates
and a report."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import click

from ..actions import solve as solve_action
from ..actions.solve import PathLike, read_settings, write_outputs
from ..core.correction import FLAG_COLUMN
from ..errors import InputError
from ..io.outputs import FIGURE_NAMES, FIGURE_PATTERNS, OutputPlan
from ..report.plots import require_matplotlib
from ..report.text import COMPACT_STRIPS
from .errors import user_errors
from .options import (
    config_opt,
    echo_result,
    focal_opt,
    force_opt,
    one_stdin,
    pairs_opt,
    params_opt,
    quiet_opt,
    setup_logging,
    unconverged_opt,
    verbose_opt,
)
from .wording import FLAGS

log = logging.getLogger("postcal")


@click.command("solve", short_help="Post-calibrate a block: parameters, corrected coordinates.")
@click.argument("block", type=click.Path(dir_okay=False, allow_dash=True))
@config_opt
@focal_opt
@pairs_opt
@params_opt
@click.option("-o", "--output", type=click.Path(dir_okay=False, allow_dash=True),
              help="Corrected block file (same rows and columns, plus dx, dy, dz and "
                   "correction_flag); '-' = stdout.")
@click.option("--report", "report_path", type=click.Path(dir_okay=False, allow_dash=True),
              help="Machine-readable report (JSON); '-' = stdout.")
@click.option("--method", type=click.Choice(["direct", "rigorous"]), default="rigorous",
              show_default=True,
              help="rigorous (default): the parameters jointly with the independent-model "
                   "adjustment, unbiased after a real block adjustment; direct: the paper's fit "
                   "of the tie-point discrepancies, for models that were not adjusted.")
@click.option("--control", "control_path", type=click.Path(dir_okay=False),
              help="control.csv (point, x, y, z, optional sx, sy, sz) for the rigorous method; "
                   "without it the datum is free (fewer parameters are estimable).")
@click.option("--points", "points_path", type=click.Path(dir_okay=False),
              help="Output, --method rigorous: the adjusted points after correction and "
                   "re-adjustment (point, kind, models, x, y, z).")
@click.option("--plots", "plots_dir", type=click.Path(file_okay=False),
              help="Also draw the figures and report.html into this folder (needs matplotlib).")
@click.option("--full", is_flag=True,
              help="The full summary (every strip, every test) also for a large block; by "
                   f"default blocks of more than {COMPACT_STRIPS} strips get a compact one.")
@unconverged_opt
@force_opt
@verbose_opt
@quiet_opt
def solve_cmd(block: str, config_path: str | None, focal_length: float | None, pairs: str | None,
              params: str | tuple[str, ...] | None, output: str | None, report_path: str | None,
              method: str, control_path: str | None, points_path: str | None, plots_dir: str | None,
              full: bool, write_unconverged: bool, force: bool, verbose: int, quiet: int) -> None:
    """Estimate the model deformation of BLOCK ('-' = stdin) and correct its coordinates.

    The summary goes to stdout; when -o or --report is '-' it goes to stderr (not with -q).
    The warnings are printed once, in its [[Warnings]].

    \b
    Examples:
      postcal solve samples/block/block.csv --config samples/block/postcal.yaml
      postcal solve samples/block/block.csv --config samples/block/postcal.yaml \\
          -o corrected.csv --report report.json --plots figures
      postcal solve block.csv --method rigorous --control control.csv --points points.csv
      cat block.csv | postcal solve - -o - > corrected.csv
    """
    setup_logging(verbose, quiet)
    one_stdin(("BLOCK", block), ("--control", control_path))
    with user_errors():
        plan = OutputPlan([("the block file", block), ("the configuration", config_path),
                           ("the control file", control_path)], force)
        plan.add("-o", output)
        plan.add("--report", report_path)
        plan.add("--points", points_path)
        plan.add("--plots", plots_dir, kind="dir", names=FIGURE_NAMES, patterns=FIGURE_PATTERNS)
        plan.check()  # every output before any work: nothing is written if one cannot be
        if plots_dir is not None:
            require_matplotlib()  # before any work: without it, nothing else changes
        overrides: dict[str, dict[str, Any]] = {}
        if focal_length is not None:
            overrides["camera"] = {"focal_length": focal_length}
        est = {k: v for k, v in (("pairs", pairs), ("params", params)) if v is not None}
        if est:
            overrides["estimation"] = est
        if points_path is not None and method != "rigorous":
            raise click.UsageError("--points needs --method rigorous (the direct method does not "
                                   "adjust the points)")
        if control_path is not None and method != "rigorous":
            raise click.UsageError("--control needs --method rigorous (the direct method uses "
                                   "only the tie-point discrepancies)")
        if block != "-" and not Path(block).exists():  # the first input is named first
            raise InputError(f"{block}: no such file")
        cfg = read_settings([config_path], overrides)
        # the files before the settings: a missing block is named before a missing focal length
        data, control = solve_action.read_inputs(block, control_path)
        cfg = solve_action.with_recorded_camera(cfg, data)  # postcal form's record of the camera
        if cfg.camera.focal_length is None:
            raise InputError(f"{config_path or 'no --config given'}: no focal length: give "
                             "camera.focal_length (mm) in the configuration or --focal-length "
                             "(a block from postcal form records it)")
        done = solve_action.run(data, cfg, method=method, control=control,
                                unconverged=write_unconverged, words=FLAGS)
        data, flags = done.block, done.uncorrected
        log.info("read %d rows, %d models in %d strips", data.kind.size, data.n_models,
                 data.n_strips)
        if output is not None and any(flags.values()):  # said of the file -o writes
            n = sum(flags.values())
            log.warning("%d %s written uncorrected (%s); see the column %s", n,
                        "row" if n == 1 else "rows",
                        ", ".join(f"{k}: {v}" for k, v in flags.items() if v), FLAG_COLUMN)

        def figures_staged(folder: PathLike, write: Any) -> None:
            with plan.staged_dir(folder) as stage:  # drawn there, moved in with the other outputs
                write(stage)

        with plan:  # outputs appear together at the end, or not at all
            page = write_outputs(done, corrected=output, report=report_path, points=points_path,
                                 figures=plots_dir, put_folder=figures_staged)
        if page is not None:
            log.info("figures and %s", page)
    if done.result.solver is not None:  # how the model systems were solved: with -v
        log.info("%s", done.result.solver.summary())
    named = None if output is None else "standard output" if output == "-" else output
    echo_result(done.summary(full=full or None, corrected_file=named),
                [output, report_path, points_path, plots_dir], nl=False)
