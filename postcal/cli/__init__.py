"""The ``postcal`` command line: a thin layer over the library, one module per command.

Conventions every command keeps (docs/cli.md): -v/-q/-V on the group, results on stdout and
diagnostics and progress on stderr, ``-`` for stdin/stdout, ``--force`` to replace an output,
exit status 0/1/2, errors as ``postcal: error: ...`` without a traceback.
"""

from __future__ import annotations

import sys

import click

from .. import __version__
from ..outputs import silence_stdout
from .adjust import adjust_cmd
from .batch import batch_cmd
from .errors import PREFIX, ComputationProblem, show_error
from .form import form_cmd
from .predict import predict_cmd
from .report import report_cmd
from .simulate import simulate_cmd
from .solve import solve_cmd

CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


class PostcalGroup(click.Group):
    """A click group that prints every error with the ``postcal: error:`` prefix."""

    def invoke(self, ctx: click.Context) -> object:
        """Run the command; a closed stdout is exit 1 with a message (click would exit silently)."""
        try:
            return super().invoke(ctx)
        except BrokenPipeError:
            silence_stdout()
            raise ComputationProblem("standard output: the reader closed the pipe before the "
                                     "output was complete; the output is cut") from None

    def main(self, args: list[str] | None = None, prog_name: str | None = None,  # type: ignore[override]
             complete_var: str | None = None, standalone_mode: bool = True, **extra: object) -> object:
        """Run the command line; a click error becomes ``postcal: error: ...`` and its exit code."""
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.Exit as exc:
            sys.exit(exc.exit_code)
        except click.ClickException as exc:
            show_error(exc)
            sys.exit(exc.exit_code)
        except (click.exceptions.Abort, KeyboardInterrupt):
            click.echo("postcal: error: interrupted", file=sys.stderr)
            sys.exit(130)
        except BrokenPipeError:  # e.g. postcal solve ... | head: the output is cut, an error
            # (normally caught in invoke, before click's own silent exit 1)
            silence_stdout()
            click.echo(f"{PREFIX}: error: standard output: the reader closed the pipe before the "
                       "output was complete; the output is cut", file=sys.stderr)
            sys.exit(1)
        sys.exit(0)


@click.group(cls=PostcalGroup, context_settings=CONTEXT, epilog="""\b
Examples (on the sample blocks of the repository):
  postcal solve samples/block/block.csv --config samples/block/postcal.yaml
  postcal -q solve samples/block/block.csv --config samples/block/postcal.yaml \\
      -o corrected.csv --report report.json
  postcal report report.json --out figures
  postcal simulate --config samples/photo/sim.yaml --out sim

'postcal COMMAND -h' shows the options and examples of a command.""")
@click.option("-v", "--verbose", count=True, help="More messages on stderr (-vv: debug).")
@click.option("-q", "--quiet", count=True,
              help="Fewer messages on stderr: no warnings, no progress (-qq: errors only).")
@click.version_option(__version__, "-V", "--version", prog_name="postcal")
def main(verbose: int, quiet: int) -> None:
    """Post-calibration of independent-model photogrammetric blocks.

    Results go to stdout, messages and progress to stderr. Angles are shown in the display unit
    (display.angle_unit, default mgon), files hold SI units (rad, m; p in um).
    """


# batch is maintained in cli/batch.py; its one-line help and examples are set here, with the others
batch_cmd.short_help = "Post-calibrate many blocks, locally or on a Dask cluster."
batch_cmd.epilog = """\b
Examples:
  postcal batch blocks/* --out results --jobs 2
  postcal batch blocks/* --out results --method rigorous --resume"""

main.add_command(solve_cmd)
main.add_command(adjust_cmd)
main.add_command(simulate_cmd)
main.add_command(predict_cmd)
main.add_command(batch_cmd)
main.add_command(report_cmd)
main.add_command(form_cmd)
