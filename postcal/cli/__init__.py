"""The ``postcal`` command line: a thin layer over the library, one module per command.

Each command's module is imported only when that command runs (or its help is shown):
``postcal --help`` loads click and nothing of numpy, scipy or pandas.
"""

from __future__ import annotations

import importlib
import os

import click

from .. import __version__
from ..threads import ENV as THREADS_ENV
from ..threads import blas_threads, requested

# command name -> (module, attribute, one-line help for ``postcal --help``)
COMMANDS = {
    "solve": ("solve", "solve_cmd", "Estimate the model deformation of BLOCK and correct its coordinates."),
    "adjust": ("adjust", "adjust_cmd", "Independent-model block adjustment of BLOCK."),
    "simulate": ("simulate", "simulate_cmd", "Simulate a block from photographs."),
    "predict": ("predict", "predict_cmd", "A priori accuracy of a block or a polynomial correction."),
    "batch": ("batch", "batch_cmd", "Post-calibrate many blocks, in parallel."),
    "report": ("report", "report_cmd", "Figures and an HTML page from a JSON report."),
    "form": ("form", "form_cmd", "Form a block from image measurements (relative orientation, intersection)."),
}

# the BLAS libraries read these when they load (numpy's and scipy's OpenBLAS are two libraries,
# and scipy's may load late): set before any import of numpy, they cover every library of this
# process and reach the worker processes of postcal batch; threadpoolctl (postcal.threads) then
# holds the limit for what was loaded before
_BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _blas_env(threads: int | None) -> None:
    if threads is None:  # not parsed (e.g. help of the group itself)
        try:
            threads = requested()
        except ValueError:
            return
    if threads > 0:
        for name in _BLAS_ENV:
            os.environ[name] = str(threads)


class LazyGroup(click.Group):
    """A click group that imports a command's module only when the command is used."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in COMMANDS:
            return None
        # before the command's module loads numpy (and with it the BLAS libraries, which read
        # these variables once); the group's options are parsed by now
        _blas_env(ctx.params.get("threads"))
        module, attr, _ = COMMANDS[cmd_name]
        cmd: click.Command = getattr(importlib.import_module(f".{module}", __name__), attr)
        return cmd

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # the short help without importing every command (and numpy with it)
        with formatter.section("Commands"):
            formatter.write_dl([(name, short) for name, (_, _, short) in COMMANDS.items()])


def _threads(ctx: click.Context, param: click.Parameter, value: str | None) -> int:
    try:
        return requested(value)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="postcal")
@click.option("--threads", callback=_threads, metavar="N",
              help=f"BLAS threads (0 or 'auto': all cores; default 1, or ${THREADS_ENV}). One "
                   "thread is fastest for postcal's small products on a shared machine.")
@click.pass_context
def main(ctx: click.Context, threads: int) -> None:
    """Post-calibration of independent-model photogrammetric blocks."""
    _blas_env(threads)
    # held until the command returns (the group's context closes after its subcommand)
    ctx.with_resource(blas_threads(threads))
