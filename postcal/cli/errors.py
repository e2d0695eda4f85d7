"""Map library errors to click exceptions: input errors exit 2, computation errors exit 1."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import click

from ..errors import ComputationError, InputError


class InputProblem(click.ClickException):
    """Bad input (file, configuration, option value): exit status 2, no traceback."""

    exit_code = 2


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    try:
        yield
    except InputError as exc:
        raise InputProblem(str(exc)) from None
    except ComputationError as exc:
        raise click.ClickException(str(exc)) from None
