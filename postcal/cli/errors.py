"""Map library errors to click exceptions: input errors exit 2, computation errors exit 1.

Every message is one ``postcal: ...`` line on stderr, never a traceback.  Numerical failures
that escape the solvers' own guards (numpy's LinAlgError, an overflow) are computation errors
with a stated reason; a closed output pipe is an error too (the output is cut).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import IO, Any

import click
import numpy as np

from ..errors import ComputationError, InputError
from ..outputs import silence_stdout


class _Problem(click.ClickException):
    def show(self, file: IO[Any] | None = None) -> None:
        click.echo(f"postcal: {self.format_message()}", file=file, err=True)


class InputProblem(_Problem):
    """Bad input (file, configuration, option value): exit status 2, no traceback."""

    exit_code = 2


class ComputationProblem(_Problem):
    """Valid input, but the computation cannot be done: exit status 1, with the reason."""

    exit_code = 1


_NUMERIC = (np.linalg.LinAlgError, FloatingPointError, OverflowError, ZeroDivisionError)


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    try:
        yield
    except InputError as exc:
        raise InputProblem(str(exc)) from None
    except ComputationError as exc:
        raise ComputationProblem(str(exc)) from None
    except _NUMERIC as exc:  # the last guard: a solver met numbers it cannot handle
        raise ComputationProblem(
            f"the computation failed numerically ({type(exc).__name__}: {exc}); the data or the "
            "settings are degenerate (coincident points, an extreme sd or focal length); check "
            "them, or run with -v to see the stage") from None
    except BrokenPipeError:
        silence_stdout()
        raise ComputationProblem("standard output: the reader closed the pipe before the output "
                                 "was complete; the output is cut") from None


class PostcalGroup(click.Group):
    """The command group; a closed stdout (``postcal solve ... | head -1``) is exit 1."""

    def invoke(self, ctx: click.Context) -> Any:
        with user_errors():
            return super().invoke(ctx)


@contextlib.contextmanager
def naming(source: str) -> Iterator[None]:
    """Errors of a computation on ``source`` name it (e.g. "no tie pairs", "singular")."""
    try:
        yield
    except (InputError, ComputationError) as exc:
        if source and source not in str(exc):
            raise type(exc)(f"{source}: {exc}") from None
        raise
