"""``postcal predict``: a priori accuracy (polynomials, the resection of one photo, a block)."""

from __future__ import annotations

import re
from collections.abc import Callable

import click

from ..actions import polynomial, resection
from ..io.configfile import read_config
from ..io.outputs import check_writable
from ..report.prediction import render_polynomial
from ..stats import accuracy
from ..stats.accuracy import Point
from .errors import InputProblem, user_errors
from .options import (
    check_focal_length,
    config_opt,
    echo_result,
    force_opt,
    one_stdin,
    quiet_opt,
    setup_logging,
    verbose_opt,
)

# m: the range of sim.yaml's flight.height; below, above: a wrong unit or a typing error
HEIGHT_RANGE = (1.0, 1e5)
SD_RANGE = (1e-6, 1.0)  # mm: the range of an image sd in a camera file (1 nm to 1 mm)

json_opt = click.option("--json", "json_path", type=click.Path(dir_okay=False, allow_dash=True),
                        help="Also write the prediction as JSON (SI units: m, rad, um); '-' = stdout.")


def _points_is_an_output(ctx: click.Context, param: click.Parameter, value: str | None) -> None:
    """``--points`` given to predict: refused, it is an output of solve and adjust (docs/cli.md:
    one flag, one meaning on every command)."""
    if value is not None:
        raise click.UsageError("--points is an output of postcal solve and adjust (the adjusted "
                               "points); predict reads its image points with --image-points FILE")


def image_points_opt(help: str) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """``--image-points FILE`` (required input) and a hidden ``--points`` that says so."""
    def decorate(f: Callable[..., None]) -> Callable[..., None]:
        f = click.option("--points", "points_output", hidden=True, expose_value=False,
                         callback=_points_is_an_output, is_eager=True)(f)
        return click.option("--image-points", "points_path", type=click.Path(dir_okay=False),
                            required=True, help=help)(f)
    return decorate


@click.group("predict", short_help="A priori accuracy: polynomial, resection, block.")
def predict_cmd() -> None:
    """A priori accuracy and the influence of unmodelled errors (docs/method.md section 9).

    \b
    Examples:
      postcal predict block --sim samples/photo/sim.yaml
      postcal predict polynomial --degree 3 --image-points samples/photo/scheme2.csv \\
          --unmodelled-degree 4
      postcal predict resection --image-points samples/photo/scheme2.csv --focal-length 152 \\
          --height 1520 --unmodelled 1,x,y,xy,x2,y2,xy2,x2y,x3,y3
    """


def _result(text: str, json_path: str | None) -> None:
    """The printed result on stdout, or on stderr when the JSON goes to stdout; with -q only
    without --json (then it is the result)."""
    echo_result(text, [json_path], nl=False)


def _terms(ctx: click.Context, param: click.Parameter, value: str | None) -> list[tuple[int, int]] | None:
    if value is None:
        return None
    try:
        return [accuracy.parse_term(t) for t in value.split(",") if t.strip()]
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


AT_NUMBER = r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(mm)?\s*"


def _points(ctx: click.Context, param: click.Parameter, values: tuple[str, ...]) -> list[Point]:
    """``--at XI,ETA`` (normalised by c) or ``--at X,Ymm`` (in the unit of the image points)."""
    out = []
    for value in values:
        m = re.fullmatch(AT_NUMBER + "," + AT_NUMBER, value)
        if not m:
            raise click.BadParameter(f"{value!r}: give two numbers, normalised (e.g. 1,1 or "
                                     "0.5,-1) or in the unit of the image points with mm "
                                     "(e.g. 90,90mm)")
        mm = bool(m.group(2)) or bool(m.group(4))
        if m.group(2) and not m.group(4):
            raise click.BadParameter(f"{value!r}: mm on x only; give both numbers in mm "
                                     "(90,45mm) or both normalised (1,0.5)")
        out.append((float(m.group(1)), float(m.group(3)), not mm))
    return out


def at_opt(what: str) -> Callable[[Callable[..., None]], Callable[..., None]]:
    return click.option("--at", "at", multiple=True, callback=_points, metavar="X,Y",
                        help=f"Also {what} at this point (formula (26)): normalised x/c, y/c "
                             "(1,1 is the corner x = y = c) or with mm in the unit of the image "
                             "points (90,45mm). Repeatable.")


@predict_cmd.command("polynomial", short_help="Q_xi, D_v, G_u_xi of a fitted polynomial.")
@click.option("--degree", type=click.IntRange(0, 8), required=True, help="Degree of the polynomial.")
@image_points_opt("Input: CSV of points with columns x, y in any unit (they are "
                  "normalised; optional id).")
@click.option("--unmodelled", callback=_terms, help="Unmodelled terms, e.g. xy3,x2y2,x3y,x4,y4.")
@click.option("--unmodelled-degree", type=click.IntRange(1, 10),
              help="All terms of this degree are the unmodelled ones.")
@at_opt("give the dispersion and G_u_xi")
@json_opt
@force_opt
@verbose_opt
@quiet_opt
def polynomial_cmd(degree: int, points_path: str, unmodelled: list[tuple[int, int]] | None,
                   unmodelled_degree: int | None, at: list[Point], json_path: str | None,
                   force: bool, verbose: int, quiet: int) -> None:
    """Q_xi, D_v, K_V and G_u_xi of a power polynomial fitted to the points (the paper's
    section 2), and with --at formula (26) at a point.

    \b
    Example:
      postcal predict polynomial --degree 3 --image-points samples/photo/scheme2.csv \\
          --unmodelled xy3,x2y2,x3y,x4,y4 --at 1,1 --at 0.5,0
    """
    setup_logging(verbose, quiet)
    if unmodelled and unmodelled_degree:
        raise click.UsageError("give --unmodelled or --unmodelled-degree, not both")
    with user_errors():
        check_writable(json_path, force, inputs=(points_path,))
        terms = unmodelled or ([(unmodelled_degree - j, j) for j in range(unmodelled_degree + 1)]
                               if unmodelled_degree else [])
        pred = polynomial.run(points_path, degree, terms, json_path, at)
    _result(render_polynomial(pred.to_dict()) + "\n", json_path)


@predict_cmd.command("resection", short_help="sd and correlations of one photo's orientation.")
@image_points_opt("Input: CSV with image coordinates x, y in mm (optional id).")
@click.option("--focal-length", type=float, required=True, callback=check_focal_length,
              help="Camera constant in mm.")
@click.option("--height", type=click.FloatRange(*HEIGHT_RANGE), required=True,
              help=f"Flying height above the ground in m ({HEIGHT_RANGE[0]:g} to "
                   f"{HEIGHT_RANGE[1]:g}).")
@click.option("--sd", type=click.FloatRange(*SD_RANGE), default=0.005, show_default=True,
              help=f"sd of an image coordinate in mm ({SD_RANGE[0]:g} to {SD_RANGE[1]:g}).")
@click.option("--unmodelled", callback=_terms,
              help="Systematic image errors the orientation does not model, as polynomial terms "
                   "of x and y, e.g. 1,x,y,xy,x2,y2,xy2,x2y,x3,y3: prints G_xi_x and G_xi_y.")
@at_opt("give the displacement each element absorbs (needs --unmodelled)")
@config_opt
@json_opt
@force_opt
@verbose_opt
@quiet_opt
def resection_cmd(points_path: str, focal_length: float, height: float, sd: float,
                  unmodelled: list[tuple[int, int]] | None, at: list[Point],
                  config_path: str | None, json_path: str | None, force: bool, verbose: int,
                  quiet: int) -> None:
    """Covariance of the exterior orientation of one vertical photo: numerically and, for a
    layout symmetric about both axes, by the closed form (13)-(15); its normalised form Q_xi
    (14); with --unmodelled the share of each systematic image error each element absorbs
    (G_xi_x, G_xi_y, the paper's (25)), with --at at a point (26).

    Prints the sd (mm, display unit), the correlations, Q_xi and the leakage tables; --json has
    the covariance (m, rad) and the tables.  --config is read only for display.angle_unit.

    \b
    Example:
      postcal predict resection --image-points samples/photo/scheme2.csv --focal-length 152 \\
          --height 1520 --unmodelled 1,x,y,xy,x2,y2,xy2,x2y,x3,y3 --at 1,1
    """
    setup_logging(verbose, quiet)
    one_stdin(("--image-points", points_path))
    if at and not unmodelled:
        raise click.UsageError("--at gives the leakage at a point: give the unmodelled terms "
                               "with --unmodelled too")
    with user_errors():
        cfg = read_config(config_path)
        check_writable(json_path, force, inputs=(points_path,))
        result = resection.run(points_path, focal_length, height, sd, json_path,
                               unmodelled or (), at)
    _result(result.summary(cfg.display.angle_unit) + "\n", json_path)


@predict_cmd.command("block", short_help="A priori sd and leakage for a block or a plan.")
@click.argument("block", type=click.Path(dir_okay=False, allow_dash=True), required=False)
@click.option("--sim", "sim_path", type=click.Path(dir_okay=False),
              help="sim.yaml of a planned block (instead of BLOCK): also compares tie-point schemes.")
@click.option("--control", "control_path", type=click.Path(dir_okay=False),
              help="control.csv for the rigorous method (without it: free datum).")
@config_opt
@json_opt
@force_opt
@verbose_opt
@quiet_opt
def block_cmd(block: str | None, sim_path: str | None, control_path: str | None, config_path: str | None,
              json_path: str | None, force: bool, verbose: int, quiet: int) -> None:
    """A priori sd, correlations and leakage of unmodelled effects for the direct and the
    rigorous method, for BLOCK or a planned block (--sim).

    \b
    Examples:
      postcal predict block samples/block/block.csv --config samples/block/postcal.yaml
      postcal predict block --sim samples/photo/sim.yaml
    """
    from ..actions import predict  # lazy: predict resection without it

    setup_logging(verbose, quiet)
    one_stdin(("BLOCK", block), ("--sim", sim_path), ("--control", control_path))
    if (block is None) == (sim_path is None):
        raise click.UsageError("give BLOCK or --sim sim.yaml (one of them)")
    with user_errors():
        check_writable(json_path, force, inputs=tuple(p for p in (block, sim_path, control_path,
                                                                  config_path) if p))
        pred = predict.run(block, sim_path, control_path, config_path, json_path)
    _result(pred.summary(), json_path)


__all__ = ["predict_cmd", "InputProblem"]
