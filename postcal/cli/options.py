"""Click options shared by the postcal commands, with validation in callbacks."""

from __future__ import annotations

import logging

import click

from ..parameters import parameterisation


def _params(ctx: click.Context, param: click.Parameter, value: str | None):
    if value is None or value in ("auto", "paper"):
        return value
    names = tuple(v.strip() for v in value.split(",") if v.strip())
    try:
        parameterisation(names, 5 if any(c in value for c in "45") else 3)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None
    return names


config_opt = click.option("--config", "config_path", type=click.Path(dir_okay=False),
                          help="postcal.yaml with camera, p-field and estimation settings.")
def _focal_length(ctx: click.Context, param: click.Parameter, value: float | None) -> float | None:
    from ..config import _RANGES

    lo, hi, unit = _RANGES[("camera", "focal_length")]
    if value is not None and not value > 0:  # NaN fails too
        raise click.BadParameter(f"must be positive, not {value:g} (it lies between {lo:g} and "
                                 f"{hi:g} {unit})")
    if value is not None and not lo <= value <= hi:
        raise click.BadParameter(f"must lie between {lo:g} and {hi:g} {unit}, not {value:g}")
    return value


focal_opt = click.option("--focal-length", type=float, callback=_focal_length,
                         help="Camera constant in mm (overrides camera.focal_length).")
force_opt = click.option("--force", is_flag=True, help="Replace existing output files.")
verbose_opt = click.option("-v", "--verbose", count=True,
                           help="More log messages on stderr (repeatable).")
quiet_opt = click.option("-q", "--quiet", count=True, help="Fewer messages on stderr.")
params_opt = click.option("--params", callback=_params,
                          help="'auto', 'paper' (the 9 unknowns) or a comma-separated list "
                               "such as phi1,kappa1,phi2,omega2,kappa2,pa13,pa2.")
pairs_opt = click.option("--pairs", type=click.Choice(["same-strip", "all"]),
                         help="Tie pairs used block-wide (overrides estimation.pairs).")


def setup_logging(verbose: int, quiet: int) -> None:
    """-v/-q to a logging level on stderr (default WARNING)."""
    level = max(logging.DEBUG, min(logging.CRITICAL, logging.WARNING - 10 * (verbose - quiet)))
    logging.basicConfig(level=level, format="postcal: %(levelname)s: %(message)s", force=True)
