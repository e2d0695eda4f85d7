"""Map library errors to click exceptions and print every error as ``postcal: error: ...``.

Exit status (docs/cli.md): 0 done, 1 a computation that cannot be done (or, for ``batch``, some
block failed), 2 bad input or usage.  Never a traceback.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

import click

from ..errors import ComputationError, InputError, printable
from .wording import FLAGS

PREFIX = "postcal"


class InputProblem(click.ClickException):
    """Bad input (file, configuration, option value): exit status 2, no traceback."""

    exit_code = 2

    def show(self, file: object = None) -> None:  # click's signature
        show_error(self)


class ComputationProblem(click.ClickException):
    """A computation that cannot be done: exit status 1."""

    def show(self, file: object = None) -> None:
        show_error(self)


def show_error(exc: click.ClickException) -> None:
    """Print a click exception on stderr with the ``postcal: error:`` prefix of the warnings.

    Parameters
    ----------
    exc : click.ClickException
        The exception; a usage error also prints the usage line and the help hint.
    """
    err = sys.stderr
    if isinstance(exc, click.UsageError) and exc.ctx is not None:
        click.echo(exc.ctx.get_usage(), file=err)
        if exc.ctx.command.get_help_option(exc.ctx) is not None:
            click.echo(f"Try '{exc.ctx.command_path} -h' for help.", file=err)
    click.echo(f"{PREFIX}: error: {printable(exc.format_message())}", file=err)


def _numeric(exc: BaseException) -> bool:
    """A numerical failure (numpy is imported only when one is possible: ``--help`` stays
    numpy-free)."""
    if isinstance(exc, (FloatingPointError, OverflowError, ZeroDivisionError)):
        return True
    np = sys.modules.get("numpy")
    return np is not None and isinstance(exc, np.linalg.LinAlgError)


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Turn :class:`InputError` into exit status 2 and :class:`ComputationError` into 1.

    Numerical failures that escape the solvers' own guards (numpy's LinAlgError, an overflow)
    are computation errors with a stated reason; a closed output pipe is exit 1 too (the output
    is cut).
    """
    try:
        yield
    except InputError as exc:
        raise InputProblem(exc.worded(FLAGS)) from None
    except ComputationError as exc:
        raise ComputationProblem(exc.worded(FLAGS)) from None
    except BrokenPipeError:
        from ..io.atomic import silence_stdout

        silence_stdout()
        raise ComputationProblem("standard output: the reader closed the pipe before the output "
                                 "was complete; the output is cut") from None
    except Exception as exc:
        if not _numeric(exc):
            raise
        # the last guard: a solver met numbers it cannot handle
        raise ComputationProblem(
            f"the computation failed numerically ({type(exc).__name__}: {exc}); the data or the "
            "settings are degenerate (coincident points, an extreme sd or focal length); check "
            "them, or run with -v to see the stage") from None
