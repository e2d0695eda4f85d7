"""The ``postcal`` command line: a thin layer over the library, one module per command.

Conventions every command keeps (docs/cli.md): -v/-q/-V on the group, results on stdout and
diagnostics and progress on stderr, ``-`` for stdin/stdout, ``--force`` to replace an output,
exit status 0/1/2, errors as ``postcal: error: ...`` without a traceback.

Each command's module is imported only when that command runs (or its help is shown):
``postcal --help`` loads click and nothing of numpy, scipy or pandas.
"""

from __future__ import annotations

import importlib
import os
import sys
from typing import NoReturn

import click

from .. import __version__
from ..errors import InputError
from ..threads import BLAS_ENV, blas_threads, factor_method, requested
from ..threads import ENV as THREADS_ENV
from .errors import PREFIX, ComputationProblem, InputProblem, show_error

CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}

# command name -> (module, attribute, one-line help for ``postcal --help``)
COMMANDS = {
    "solve": ("solve", "solve_cmd", "Post-calibrate a block: parameters, corrected coordinates."),
    "adjust": ("adjust", "adjust_cmd", "Independent-model block adjustment."),
    "simulate": ("simulate", "simulate_cmd", "Simulate a block from photographs, with its truth."),
    "predict": ("predict", "predict_cmd", "A priori accuracy: polynomial, resection, block."),
    "batch": ("batch", "batch_cmd", "Post-calibrate many blocks, locally or on a Dask cluster."),
    "report": ("report", "report_cmd", "Figures and one HTML page from a report.json."),
    "form": ("form", "form_cmd", "Form the models of a block from the image measurements."),
}

# the BLAS libraries read these when they load (numpy's and scipy's OpenBLAS are two libraries,
# and scipy's may load late): set before any import of numpy, they cover every library of this
# process and reach the worker processes of postcal batch; threadpoolctl (postcal.threads) then
# holds the limit for what was loaded before
def _blas_env(threads: int | None) -> None:
    if threads is None:  # not parsed (e.g. help of the group itself)
        try:
            threads = requested()
        except ValueError:
            return
    if threads > 0:
        for name in BLAS_ENV:
            os.environ[name] = str(threads)



def _exit_flushed(code: int) -> NoReturn:
    """Exit with ``code`` once what is left for stdout is written; if it cannot be (a closed
    pipe, a full device), say so and exit 1."""
    try:
        sys.stdout.flush()
    except (OSError, ValueError) as exc:  # a stream without the checks of checked_stdout
        from ..io.atomic import silence_stdout, write_error

        silence_stdout()
        error = write_error(exc, "standard output", "the output is cut") \
            if isinstance(exc, OSError) else exc
        click.echo(f"{PREFIX}: error: {error}", file=sys.stderr)
        sys.exit(code or 1)
    except Exception as exc:  # a postcal error of checked_stdout's stream
        click.echo(f"{PREFIX}: error: {exc}", file=sys.stderr)
        sys.exit(code or 1)
    sys.exit(code)


class _ClosedStdin:
    """Standard input of a process started without one (``<&-``): reading it is an input
    error that says so (``-`` names it)."""

    buffer: _ClosedStdin

    def __init__(self) -> None:
        self.buffer = self

    def read(self, *_: object) -> bytes:
        raise InputError("<stdin>: standard input is closed (the command was started without "
                         "one); give the file's name instead of -")

    def isatty(self) -> bool:
        return False


class StdoutClosed(OSError):
    """A write to the standard output of a process started without one."""


class _ClosedStdout:
    """Standard output of a process started without one (``>&-``): nothing printed is fine (the
    results in files, ``-q``), writing a byte is the error of a closed output."""

    buffer: _ClosedStdout

    def __init__(self) -> None:
        self.buffer = self

    def write(self, _: object) -> int:
        import errno

        raise StdoutClosed(errno.EBADF, "standard output is closed (the command was started "
                           "without one)")

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False


def _closed_streams() -> None:
    """Stand-ins for the standard streams a process was started without."""
    if sys.stdin is None:
        sys.stdin = _ClosedStdin()
    if sys.stdout is None:
        sys.stdout = _ClosedStdout()


class PostcalGroup(click.Group):
    """A click group that prints every error with the ``postcal: error:`` prefix and imports a
    command's module only when the command is used."""

    def invoke(self, ctx: click.Context) -> object:
        """Run the command; a closed stdout is exit 1 with a message (click would exit silently),
        and so is any other failure to write the results to stdout (a full device)."""
        from ..errors import InputError, PostcalError
        from ..io.atomic import checked_stdout  # numpy-free: loaded when needed

        checked_stdout()  # every byte written or an error (also with PYTHONUNBUFFERED)
        try:
            return super().invoke(ctx)
        except PostcalError as exc:  # writing the summary failed: outside the command's guard
            problem = InputProblem if isinstance(exc, InputError) else ComputationProblem
            raise problem(str(exc)) from None
        except BrokenPipeError:
            from ..io.atomic import silence_stdout  # numpy-free help: loaded when needed

            silence_stdout()
            raise ComputationProblem("standard output: the reader closed the pipe before the "
                                     "output was complete; the output is cut") from None

    def main(self, args: list[str] | None = None, prog_name: str | None = None,  # type: ignore[override]
             complete_var: str | None = None, standalone_mode: bool = True, **extra: object) -> object:
        """Run the command line; a click error becomes ``postcal: error: ...`` and its exit code."""
        _closed_streams()
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.Exit as exc:
            _exit_flushed(exc.exit_code)
        except SystemExit as exc:  # a command's own exit status (batch: 1 when a block failed)
            _exit_flushed(exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 1)
        except click.ClickException as exc:
            show_error(exc)
            _exit_flushed(exc.exit_code)
        except (click.exceptions.Abort, KeyboardInterrupt):
            click.echo("postcal: error: interrupted", file=sys.stderr)
            sys.exit(130)
        except StdoutClosed as exc:  # the help or the summary of a process without stdout
            click.echo(f"{PREFIX}: error: {exc.strerror}: nothing printed", file=sys.stderr)
            sys.exit(1)
        except BrokenPipeError:  # e.g. postcal solve ... | head: the output is cut, an error
            # (normally caught in invoke, before click's own silent exit 1)
            from ..io.atomic import silence_stdout

            silence_stdout()
            click.echo(f"{PREFIX}: error: standard output: the reader closed the pipe before the "
                       "output was complete; the output is cut", file=sys.stderr)
            sys.exit(1)
        _exit_flushed(0)

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        """``postcal`` alone prints its help (usage, commands, examples) on stdout and exits 0,
        as ``postcal -h`` does: nothing went wrong (docs/cli.md)."""
        if not args:
            click.echo(ctx.get_help())
            ctx.exit(0)
        return super().parse_args(ctx, args)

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
        if cmd_name == "batch":
            # batch is maintained in cli/batch.py; its one-line help and examples are set here,
            # with the others
            cmd.short_help = COMMANDS["batch"][2]
            cmd.epilog = BATCH_EPILOG
        return cmd

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # the short help without importing every command (and numpy with it)
        with formatter.section("Commands"):
            formatter.write_dl([(name, short) for name, (_, _, short) in COMMANDS.items()])


BATCH_EPILOG = """\b
Examples:
  postcal batch blocks/* --out results --jobs 2
  postcal batch blocks/* --out results --method rigorous --resume"""


def _threads(ctx: click.Context, param: click.Parameter, value: str | None) -> int:
    try:
        return requested(value)
    except InputError as exc:  # $POSTCAL_THREADS, not the option: the message names it
        raise InputProblem(str(exc)) from None
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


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
@click.option("--threads", callback=_threads, metavar="N",
              help=f"BLAS threads (0 or 'auto': all cores; default 1, or ${THREADS_ENV}). One "
                   "thread is fastest for postcal's small products on a shared machine.")
@click.version_option(__version__, "-V", "--version", prog_name="postcal")
@click.pass_context
def main(ctx: click.Context, verbose: int, quiet: int, threads: int) -> None:
    """Post-calibration of independent-model photogrammetric blocks.

    Results go to stdout, messages and progress to stderr. Angles are shown in the display unit
    (display.angle_unit, default mgon), files hold SI units (rad, m; p in um).
    """
    try:  # $POSTCAL_THREADS was read by --threads's callback (where the option is not given)
        factor_method()  # $POSTCAL_FACTOR, before any work (docs/cli.md, Environment)
    except InputError as exc:
        raise InputProblem(str(exc)) from None
    _blas_env(threads)
    # held until the command returns (the group's context closes after its subcommand)
    ctx.with_resource(blas_threads(threads))
