"""The action of ``postcal predict polynomial``: read the image points, predict the precision
of a fitted power polynomial and the leakage of unmodelled terms (docs/method.md section 9, the
paper's section 2), write the JSON."""

from __future__ import annotations

from collections.abc import Sequence

from ..io.control import read_points
from ..io.writers import write_json
from ..stats import accuracy
from ..stats.accuracy import Point, PolynomialPrediction
from .solve import PathLike


def run(points: PathLike, degree: int, unmodelled: Sequence[tuple[int, int]] = (),
        json: PathLike | None = None, at: Sequence[Point] = ()) -> PolynomialPrediction:
    """Q_xi, D_v, K_V and G_u_xi of a polynomial of ``degree`` fitted to the points (columns x,
    y), with the ``unmodelled`` terms (k, l) of x^k y^l, and formula (26) at the points ``at``;
    written to ``json`` if given."""
    pts = read_points(points)
    pred = accuracy.predict_polynomial(pts["x"].to_numpy(), pts["y"].to_numpy(), degree,
                                       unmodelled, [str(i) for i in pts["id"]], at)
    if json:
        write_json(json, pred.to_dict())
    return pred
