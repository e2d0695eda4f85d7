"""``postcal batch``: many blocks in one run, locally in worker processes or on a Dask cluster."""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import click

from .. import progress
from ..batch.jobs import SUMMARY, check_outputs, discover
from ..batch.run import run_batch
from ..batch.summary import counts, format_summary
from ..core.block import listing
from ..io.configfile import read_config
from ..io.outputs import OutputPlan
from ..io.writers import write_csv
from ..report.plots import require_matplotlib
from . import options
from .errors import InputProblem, user_errors
from .options import (
    config_opt,
    force_opt,
    progress_enabled,
    quiet_opt,
    setup_logging,
    verbose_opt,
    verbosity,
)
from .wording import FLAGS

# batch has no --write-unconverged: a block that does not converge is one row of the summary,
# and postcal solve writes it anyway
BATCH_WORDS = {**FLAGS, "unconverged": "postcal solve --write-unconverged on that block"}


class ProgressBar:
    """Blocks finished, on stderr, once the batch has run for ``delay`` seconds.

    Only on a terminal (nothing in a redirected stderr): one line redrawn in place.

    Parameters
    ----------
    enabled : bool
        False (``-q``) to show nothing.
    delay : float
        Seconds before the first display.
    """

    def __init__(self, enabled: bool = True, delay: float = 1.0) -> None:
        self.enabled, self.delay = enabled, delay
        self.t0 = time.monotonic()
        self.last: float | None = None
        self.shown = (-1, -1)
        self.tty = options.on_terminal()

    def __call__(self, finished: int, total: int) -> None:
        now = time.monotonic()
        if not self.enabled or not self.tty or now - self.t0 < self.delay:
            return
        elapsed = now - self.t0
        bar_w = 30
        fill = bar_w * finished // max(total, 1)
        eta = f", about {elapsed / finished * (total - finished):.0f} s left" if 0 < finished < total else ""
        text = (f"blocks [{'#' * fill}{'-' * (bar_w - fill)}] {finished}/{total}, {elapsed:.0f} s"
                f"{eta}")
        sys.stderr.write("\r" + text.ljust(79)[:79])
        sys.stderr.flush()
        self.last, self.shown = now, (finished, total)

    def close(self) -> None:
        """End the redrawn line."""
        if self.tty and self.last is not None:
            sys.stderr.write("\n")
            sys.stderr.flush()


@contextlib.contextmanager
def _os_errors() -> Iterator[None]:
    """A file-system error of the batch itself (the output folder, summary.csv): exit 2 naming
    the file, no traceback."""
    try:
        yield
    except OSError as exc:
        where = exc.filename or "postcal batch"
        raise InputProblem(f"{where}: {exc.strerror or exc}") from None


@click.command("batch")
@click.argument("blocks", nargs=-1, required=True, type=click.Path())
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Output folder: one sub-folder per block (named after the block's folder or "
                   "file) and summary.csv.")
@config_opt
@click.option("--method", type=click.Choice(["direct", "rigorous"]), default="rigorous",
              show_default=True, help="As for postcal solve (rigorous uses a folder's control.csv).")
@click.option("--jobs", "n_jobs", type=click.IntRange(min=1), default=None,
              help="Worker processes on this machine (default: the number of cores).")
@click.option("--scheduler", help="Address of a Dask distributed scheduler (needs Dask: in a "
                                  "clone `pip install -e '.[dask]'`).")
@click.option("--plots", is_flag=True,
              help="Also the figures and report.html of each block (needs matplotlib; about "
                   "5 s a block).")
@click.option("--resume", is_flag=True,
              help="Rerun only the blocks whose inputs, configuration, method or options changed "
                   "since their outputs were written (or that failed); keep the others.")
@force_opt
@verbose_opt
@quiet_opt
def batch_cmd(blocks: tuple[str, ...], out_dir: str, config_path: str | None, method: str,
              n_jobs: int | None, scheduler: str | None, plots: bool, resume: bool, force: bool,
              verbose: int, quiet: int) -> None:
    """Post-calibrate BLOCKS (files, or folders with block.csv, postcal.yaml, control.csv).

    Exit status 0 when every block succeeded or was up to date, 1 when some failed (input
    errors, worker deaths, internal errors), 2 for a usage error.
    """
    setup_logging(verbose, quiet)
    progress.enable(False)  # the jobs' bar below; no stage lines from inside the jobs
    if scheduler and n_jobs:
        raise click.UsageError("--jobs and --scheduler exclude each other")
    with user_errors(), _os_errors():
        if plots:
            require_matplotlib()
        jobs = discover(blocks)
        cfg = read_config(config_path)  # fail early on a bad common configuration
        common = str(Path(config_path).resolve()) if config_path else None
        out = Path(out_dir)
        check_outputs(jobs, out, common, force=force, resume=resume)
        summary_before = (out / SUMMARY).exists()  # then replaced (--force, --resume)
        out.mkdir(parents=True, exist_ok=True)
        bar = ProgressBar(enabled=progress_enabled())  # -q of the group or the command
        try:
            # the plan of the start holds to the end: a block folder or summary.csv that
            # another run wrote meanwhile is not replaced without --force
            table = run_batch(jobs, str(out.resolve()), common, method,
                              n_jobs or os.cpu_count() or 1, scheduler, resume, bar, plots=plots,
                              angle_unit=cfg.display.angle_unit, words=BATCH_WORDS, force=force)
        finally:
            bar.close()
        with OutputPlan(force=force or summary_before):
            write_csv(out / SUMMARY, table)
    n = counts(table)
    if verbosity() < 0:  # -q: nothing but errors (the blocks that failed)
        for _, row in table[table["status"].isin(["failed", "error"])].iterrows():
            click.echo(f"postcal: error: {row['block']}: {row['message']}", err=True)
    else:
        click.echo(format_summary(table))
        parts = [f"{n['ok']} ok"]
        if n["skipped"]:
            parts.append(f"{n['skipped']} skipped (up to date)")
        if n["failed"]:
            parts.append(f"{n['failed']} failed")
        if n["error"]:
            parts.append(f"{n['error']} internal error{'s' * (n['error'] != 1)}")
        click.echo(f"{len(table)} block{'s' * (len(table) != 1)}: {', '.join(parts)}; summary: "
                   f"{out / SUMMARY}")
    conflicts = table.attrs.get("conflicts") or []
    if conflicts:  # two batches on one --out: a usage error, as for postcal solve (docs/cli.md)
        raise InputProblem(f"{out}: block {listing(conflicts)}: another run wrote into "
                           f"{'its folder' if len(conflicts) == 1 else 'their folders'} after "
                           "this batch started (two batches on one --out?); those outputs were "
                           "not replaced and the rows say so in summary.csv; use --force to "
                           "replace them, or another --out")
    sys.exit(1 if n["failed"] or n["error"] else 0)
