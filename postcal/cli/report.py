"""``postcal report``: figures and an HTML page from a JSON report (no re-solving)."""

from __future__ import annotations

import time
from pathlib import Path

import click

from ..io.outputs import FIGURE_NAMES, FIGURE_PATTERNS, OutputPlan
from ..io.reportfile import load_report  # size, JSON, depth, schema, consistency (issue 24)
from ..report.figures import write_report
from ..report.plots import require_matplotlib
from . import options
from .errors import user_errors
from .options import echo_result, force_opt, quiet_opt, setup_logging, verbose_opt, verbosity
from .wording import FLAGS


@click.command("report", short_help="Figures and one HTML page from a report.json.")
@click.argument("report_path", type=click.Path(dir_okay=False, allow_dash=True))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Folder for the PNG figures and report.html (created).")
@click.option("--per-strip", is_flag=True,
              help="The per-strip figures of every strip (default: only of the strips that fail a "
                   "test, the worst 6).")
@force_opt
@verbose_opt
@quiet_opt
def report_cmd(report_path: str, out_dir: str, per_strip: bool, force: bool, verbose: int,
               quiet: int) -> None:
    """Draw the figures of REPORT_PATH (report.json of postcal solve; '-' = stdin) and one
    self-contained report.html. Needs matplotlib: in the project's .venv
    `pip install -e '.[plot]'` (from a clone) or `pip install matplotlib`.

    Block-level figures always; per-strip figures for the strips that fail a test, or for all
    with --per-strip. Progress on stderr when it takes more than a second (not with -q).
    Existing figures and report.html are replaced only with --force.

    \b
    Examples:
      postcal solve samples/block/block.csv --config samples/block/postcal.yaml \\
          --report report.json
      postcal report report.json --out figures
      postcal report report.json --out figures --per-strip --force
    """
    setup_logging(verbose, quiet)
    with user_errors():
        require_matplotlib()
        plan = OutputPlan([("the report", report_path)], force)
        plan.add("--out", out_dir, kind="dir", names=FIGURE_NAMES, patterns=FIGURE_PATTERNS)
        plan.check()  # before any work: an input among the outputs, no parent folder, read-only
        report = load_report(report_path)
        t0 = time.perf_counter()
        show = verbosity() >= 0

        tty = options.on_terminal()  # progress only on a terminal: nothing in a log file

        def progress(done: int, total: int, name: str) -> None:
            if not show or not tty or time.perf_counter() - t0 <= 1.0:
                return
            text = f"postcal: report: figure {done} of {total} ({name})"
            click.echo("\r" + text.ljust(70), nl=done == total, err=True)  # one line, rewritten

        with plan, plan.staged_dir(out_dir) as stage:  # moved into --out when all are drawn
            page, figures = write_report(report, stage, per_strip=per_strip or None,
                                         progress=progress, words=FLAGS)
        echo_result(f"{len(figures)} figures and {Path(out_dir) / page.name}", [out_dir])
