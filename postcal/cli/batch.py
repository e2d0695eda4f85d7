"""``postcal batch``: many blocks in one run, locally in processes or on a Dask cluster."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import click

from ..batch import discover, format_summary, run_batch
from ..config import ANGLE_UNITS
from ..reading import read_config, write_csv
from .errors import user_errors
from .options import config_opt, quiet_opt, setup_logging, verbose_opt


@click.command("batch")
@click.argument("blocks", nargs=-1, required=True, type=click.Path())
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Output folder: one sub-folder per block and summary.csv.")
@config_opt
@click.option("--method", type=click.Choice(["direct", "rigorous"]), default="direct",
              show_default=True, help="As for postcal solve (rigorous uses a folder's control.csv).")
@click.option("--jobs", "n_jobs", type=click.IntRange(min=1), default=None,
              help="Parallel processes on this machine (default: the number of cores).")
@click.option("--scheduler", help="Address of a Dask distributed scheduler (needs postcal[dask]).")
@click.option("--plots", is_flag=True,
              help="Also the figures and report.html of each block (needs matplotlib; about "
                   "5 s a block).")
@click.option("--resume", is_flag=True,
              help="Skip blocks whose outputs are complete and newer than their inputs.")
@verbose_opt
@quiet_opt
def batch_cmd(blocks, out_dir, config_path, method, n_jobs, scheduler, plots, resume, verbose,
              quiet):
    """Post-calibrate BLOCKS (files, or folders with block.csv, postcal.yaml, control.csv).

    Exit status 0 when every block succeeded, 1 when some failed, 2 for a usage error.
    """
    setup_logging(verbose, quiet)
    if scheduler and n_jobs:
        raise click.UsageError("--jobs and --scheduler exclude each other")
    with user_errors():
        if plots:
            from ..figures import require_matplotlib

            require_matplotlib()
        jobs = discover(blocks)
        cfg = read_config(config_path)  # fail early on a bad common configuration
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        with click.progressbar(length=len(jobs), label="blocks", file=sys.stderr) as bar:
            table = run_batch(jobs, str(out), config_path, method, n_jobs or os.cpu_count() or 1,
                              scheduler, resume, bar.update, plots=plots)
        write_csv(out / "summary.csv", table)
    unit = cfg.display.angle_unit
    click.echo(format_summary(table, ANGLE_UNITS[unit], unit))
    failed = int((table["status"] == "failed").sum())
    click.echo(f"{len(table) - failed} of {len(table)} blocks done; summary: {out / 'summary.csv'}")
    sys.exit(1 if failed else 0)
