"""``postcal report``: figures and an HTML page from a JSON report (no re-solving)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from ..errors import InputError
from ..figures import write_report
from ..outputs import FIGURE_NAMES, FIGURE_PATTERNS, OutputPlan
from .errors import user_errors
from .options import quiet_opt, setup_logging, verbose_opt


def load_report(path: str) -> dict:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such report")
    try:
        report = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: not a JSON report: {exc}") from None
    if not isinstance(report, dict) or report.get("postcal_report") != 1 or "block" not in report:
        raise InputError(f"{p}: not a report of postcal solve (write one with solve --report)")
    return report


@click.command("report")
@click.argument("report_path", type=click.Path(dir_okay=False))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Folder for the PNG figures and report.html.")
@verbose_opt
@quiet_opt
def report_cmd(report_path, out_dir, verbose, quiet):
    """Draw the figures of REPORT (report.json of postcal solve) and one self-contained HTML
    page; needs matplotlib (pip install 'postcal[plot]')."""
    setup_logging(verbose, quiet)
    with user_errors():
        plan = OutputPlan([("the report", report_path)], force=True)  # it redraws by design
        plan.add("--out", out_dir, kind="dir", names=FIGURE_NAMES, patterns=FIGURE_PATTERNS)
        plan.check()
        report = load_report(report_path)
        with plan, plan.immediate_dir(out_dir):
            page, figures = write_report(report, out_dir)
    click.echo(f"{len(figures)} figures and {page}")
