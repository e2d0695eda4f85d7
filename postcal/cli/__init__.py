"""The ``postcal`` command line: a thin layer over the library, one module per command."""

from __future__ import annotations

import click

from .. import __version__
from .adjust import adjust_cmd
from .batch import batch_cmd
from .errors import PostcalGroup
from .form import form_cmd
from .predict import predict_cmd
from .report import report_cmd
from .simulate import simulate_cmd
from .solve import solve_cmd


@click.group(cls=PostcalGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="postcal")
def main() -> None:
    """Post-calibration of independent-model photogrammetric blocks."""


main.add_command(solve_cmd)
main.add_command(adjust_cmd)
main.add_command(simulate_cmd)
main.add_command(predict_cmd)
main.add_command(batch_cmd)
main.add_command(report_cmd)
main.add_command(form_cmd)
