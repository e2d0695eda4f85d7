"""The action of ``postcal predict polynomial``: read the image points, predict the precision
of a fitted power polynomial and the leakage of unmodelled terms (docs/method.md section 9, the
paper's section 2), write the JSON."""

from __future__ import annotations

from collections.abc import Sequence

from ..io.control import read_points
from ..io.writers import write_json
from ..stats import accuracy
from ..stats.accuracy import PolynomialPrediction
from .solve import PathLike


def run(points: PathLike, degree: int, unmodelled: Sequence[tuple[int, int]] = (),
        json: PathLike | None = None) -> PolynomialPrediction:
    """Q_xi, D_v and G_u_xi of a polynomial of ``degree`` fitted to the points (columns x, y),
    with the ``unmodelled`` terms (k, l) of x^k y^l; written to ``json`` if given."""
    pts = read_points(points)
    pred = accuracy.predict_polynomial(pts["x"].to_numpy(), pts["y"].to_numpy(), degree,
                                       unmodelled)
    if json:
        write_json(json, pred.to_dict())
    return pred
