"""Click options shared by the postcal commands, with validation in callbacks."""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence

import click

from .. import progress
from ..core.parameters import parameterisation
from ..errors import printable


def _params(ctx: click.Context, param: click.Parameter,
            value: str | None) -> str | tuple[str, ...] | None:
    if value is None or value in ("auto", "paper"):
        return value
    names = tuple(v.strip() for v in value.split(",") if v.strip())
    try:
        parameterisation(names, 5 if any(c in value for c in "45") else 3)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None
    return names


def _config_path(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    """``--config -``: the YAML from stdin, kept in a temporary file for the command's run.

    The bytes are copied as they are (the reader checks the encoding) and at most one byte more
    than a configuration may have (:data:`postcal.io.yamlsafe.MAX_BYTES`) is read; messages about the
    file name it ``<stdin>``."""
    if value != "-":
        return value
    import sys
    import tempfile
    from pathlib import Path

    from ..errors import InputError
    from ..io.inputcheck import read_bounded
    from ..io.yamlsafe import MAX_BYTES, label

    ctx.meta[STDIN_READER] = "--config"  # stdin is read now: no other input may be '-'
    stdin = getattr(sys.stdin, "buffer", sys.stdin)
    try:
        data = read_bounded(stdin, "<stdin>", MAX_BYTES, "a postcal.yaml configuration")
    except InputError as exc:
        raise click.BadParameter(str(exc)) from None
    folder = tempfile.TemporaryDirectory(prefix="postcal-")
    ctx.call_on_close(folder.cleanup)
    path = Path(folder.name) / "stdin.yaml"
    path.write_bytes(data)
    label(path, "<stdin>")
    return str(path)


STDIN_READER = "postcal.stdin"  # ctx.meta: the option whose callback read stdin already


def one_stdin(*inputs: tuple[str, str | None]) -> None:
    """Refuse two inputs from standard input (``'-'``): the first would read it all, the
    second would find nothing (exit 2, before anything is read).

    Parameters
    ----------
    *inputs
        ``(name, value)`` of each input: its name on the command line (``BLOCK``,
        ``--control``) and the value given; ``--config -`` is known from its callback, which
        has read stdin already.
    """
    names = [name for name, value in inputs if value == "-"]
    ctx = click.get_current_context(silent=True)
    if ctx is not None and ctx.meta.get(STDIN_READER):
        names.insert(0, ctx.meta[STDIN_READER])
    if len(names) > 1:
        raise click.UsageError(f"{' and '.join(names)} {'both' if len(names) == 2 else 'all'} "
                               "name standard input ('-'): only one input can come from stdin; "
                               "give the other as a file" + ("s" if len(names) > 2 else ""))


config_opt = click.option("--config", "config_path", type=click.Path(dir_okay=False, allow_dash=True),
                          callback=_config_path,
                          help="postcal.yaml with camera, p-field and estimation settings; '-' = stdin.")
def check_focal_length(ctx: click.Context, param: click.Parameter, value: float | None) -> float | None:
    if value is None:
        return None
    from ..config import Camera  # here: postcal --help loads no numpy consumer
    from ..errors import InputError
    from ..settings import check_key

    try:
        checked: float = check_key(Camera(), "focal_length", value, "the value")
    except InputError as exc:
        raise click.BadParameter(str(exc)) from None
    return checked


focal_opt = click.option("--focal-length", type=float, callback=check_focal_length,
                         help="Camera constant in mm (overrides camera.focal_length).")
force_opt = click.option("--force", is_flag=True, help="Replace existing output files.")
unconverged_opt = click.option(
    "--write-unconverged", is_flag=True,
    help="Write the outputs even when an adjustment did not converge (marked in the report); "
         "by default that is an error (exit status 1) and nothing is written.")
# -v/-q belong to the group (``postcal -v solve ...``); the commands accept them too, hidden, so
# that ``postcal solve ... -q`` keeps working and means the same (docs/cli.md).
verbose_opt = click.option("-v", "--verbose", count=True, hidden=True,
                           help="More messages on stderr (repeatable).")
quiet_opt = click.option("-q", "--quiet", count=True, hidden=True,
                         help="Fewer messages on stderr: warnings and progress off (-qq: errors only).")
params_opt = click.option("--params", callback=_params,
                          help="'auto', 'paper' (the 9 unknowns) or a comma-separated list "
                               "such as phi1,kappa1,phi2,omega2,kappa2,pa13,pa2.")
pairs_opt = click.option("--pairs", type=click.Choice(["same-strip", "all"]),
                         help="Tie pairs used block-wide (overrides estimation.pairs).")


class _Formatter(logging.Formatter):
    """``postcal: warning: ...``, the prefix of the errors (cli/errors.py)."""

    def format(self, record: logging.LogRecord) -> str:
        return f"postcal: {record.levelname.lower()}: {printable(record.getMessage())}"


def verbosity(verbose: int = 0, quiet: int = 0) -> int:
    """-v count minus -q count, the group's and the command's added.

    Parameters
    ----------
    verbose, quiet : int
        The counts, used only outside a click context (inside one they are read from every
        context, the group's and the command's).

    Returns
    -------
    int
        0 by default, > 0 more messages, < 0 fewer.
    """
    ctx = click.get_current_context(silent=True)
    if ctx is None:
        return verbose - quiet
    total = 0
    while ctx is not None:
        total += int(ctx.params.get("verbose") or 0) - int(ctx.params.get("quiet") or 0)
        ctx = ctx.parent
    return total


def setup_logging(verbose: int = 0, quiet: int = 0) -> None:
    """-v/-q (of the group and the command) to a logging level on stderr (default WARNING).

    Parameters
    ----------
    verbose, quiet : int
        The counts given to the command itself (added to the group's).
    """
    level = max(logging.DEBUG, min(logging.CRITICAL, logging.WARNING - 10 * verbosity(verbose, quiet)))
    progress.enable(verbosity(verbose, quiet) >= 0)  # the stage lines of a long solve (not -q)
    handler = logging.StreamHandler()
    handler.setFormatter(_Formatter())
    logging.basicConfig(level=level, handlers=[handler], force=True)


def echo_result(text: str, outputs: Sequence[str | None], nl: bool = True) -> None:
    """A command's printed result (its summary): on stdout, on stderr where an output goes to
    stdout (``-``); with ``-q`` only where it is the command's one result (``outputs``: the
    output paths of the command, None where not asked for): ``-q`` with output files prints
    nothing but errors (docs/cli.md)."""
    asked = [o for o in outputs if o is not None]
    if verbosity() < 0 and asked:
        return
    click.echo(text, nl=nl, err="-" in asked)


def on_terminal() -> bool:
    """True where stderr is a terminal: the only place progress is shown (nothing in a log)."""
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced or closed stream
        return False


def progress_enabled() -> bool:
    """Progress on stderr unless -q."""
    return verbosity() >= 0
