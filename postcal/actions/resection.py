"""The action of ``postcal predict resection``: read the image points of one vertical photo,
compute the covariance of its exterior orientation numerically and, for a layout symmetric
about both axes, by the closed form (13)-(15), its normalised form Q_xi (14) and, for
unmodelled image errors, their leakage G_xi_x, G_xi_y (25) and (26) (docs/method.md sections 9
and 11), write the JSON."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ComputationError
from ..io.control import read_points
from ..io.writers import write_json
from ..report.prediction import render_resection
from ..stats import accuracy
from ..stats.accuracy import EO_NAMES, Point, ResectionLeakage, named
from .solve import PathLike

NORMALISATION = ("Q_xi = Q / (L_i L_j), G_xi = -diag(1/L) G diag(c^-(k+l)), L = (H/f, H/f, H/c, "
                 "f/c^2, f/c^2, 1/c) (the scales): each element as the image correction it makes "
                 "(mm at the distance c), each error term in units of its value at x = y = c "
                 "(docs/method.md section 11)")


@dataclass(frozen=True)
class Resection:
    """The a priori covariance of one photo's orientation (m, rad) and the leakage of
    unmodelled image errors into it."""

    n_points: int
    focal_length: float  # mm
    height: float  # m
    sd: float  # of an image coordinate, mm
    covariance: np.ndarray = field(repr=False)  # (6, 6), of accuracy.EO_NAMES
    closed_form: np.ndarray | None = field(default=None, repr=False)  # symmetric layouts only
    difference: float | None = None  # largest relative difference of the two cofactor matrices
    c: float = 0.0  # mm, the largest |image coordinate|
    Q_xi: np.ndarray | None = field(default=None, repr=False)  # (6, 6), normalised (14)
    leakage: ResectionLeakage | None = field(default=None, repr=False)
    at: tuple[tuple[float, float], ...] = ()  # normalised points of (26)

    def to_dict(self) -> dict[str, Any]:
        """The JSON document (``--json``)."""
        out: dict[str, Any] = {"names": list(EO_NAMES),
                               "units": ["m", "m", "m", "rad", "rad", "rad"],
                               "n_points": self.n_points, "focal_length": self.focal_length,
                               "height": self.height, "image_sd": self.sd,
                               "covariance": self.covariance.tolist(),
                               "sd": np.sqrt(np.diag(self.covariance)).tolist(),
                               "symmetric": self.closed_form is not None,
                               "closed_form_difference": self.difference, "c": self.c,
                               "scales": accuracy.resection_scales(self.focal_length, self.height,
                                                                   self.c).tolist(),
                               "scale_units": ["m/mm", "m/mm", "m/mm", "rad/mm", "rad/mm",
                                               "rad/mm"],
                               "Q_xi": None if self.Q_xi is None else self.Q_xi.tolist()}
        if self.closed_form is not None:
            out["closed_form"] = self.closed_form.tolist()
        lk = self.leakage
        if lk is not None:
            out["leakage"] = {"terms": lk.terms, "elements": list(EO_NAMES), "c": lk.c,
                              "normalisation": NORMALISATION,
                              "x": named(lk.G_x, EO_NAMES, lk.terms),
                              "y": named(lk.G_y, EO_NAMES, lk.terms),
                              "sums": {"x": dict(zip(lk.terms, lk.G_x.sum(axis=0).tolist())),
                                       "y": dict(zip(lk.terms, lk.G_y.sum(axis=0).tolist()))}}
            out["at"] = [_at(lk, xi, eta) for xi, eta in self.at]
        return out

    def summary(self, angle_unit: str = "mgon") -> str:
        """The printed sd (mm, ``angle_unit``), correlations, Q_xi and the leakage tables."""
        return render_resection(self.to_dict(), angle_unit)


def _at(lk: ResectionLeakage, xi: float, eta: float) -> dict[str, Any]:
    shares = lk.at(xi, eta)
    return {"xi": xi, "eta": eta, "x": xi * lk.c, "y": eta * lk.c,
            **{f"errors_in_{axis}": {coord: named(M, EO_NAMES, lk.terms) for coord, M in by.items()}
               for axis, by in shares.items()}}


def run(points: PathLike, focal_length: float, height: float, sd: float,
        json: PathLike | None = None, unmodelled: Sequence[tuple[int, int]] = (),
        at: Sequence[Point] = ()) -> Resection:
    """The covariance of the orientation of a vertical photo at ``height`` (m) with camera
    constant ``focal_length`` (mm), image sd ``sd`` (mm); with ``unmodelled`` terms (k, l) of
    x^k y^l their leakage G_xi_x, G_xi_y and (26) at the points ``at``; written to ``json``
    if given."""
    pts = read_points(points)
    x, y = pts["x"].to_numpy(), pts["y"].to_numpy()
    A = accuracy.resection_design(x, y, focal_length, height)
    Q = accuracy.cofactor(A)
    closed = accuracy.resection_closed_form(x, y, focal_length, height) \
        if accuracy.is_symmetric_layout(x, y) else None
    K = sd ** 2 * Q
    if not np.isfinite(K).all():  # not reached inside the ranges of the options; never NaN out
        raise ComputationError("the covariance of the resection is not finite for these "
                               "points, focal length and height; check them")
    diff = None if closed is None else float(np.abs(Q - closed).max() / np.abs(Q).max())
    c = accuracy.image_scale(x, y)
    leak = accuracy.resection_leakage(x, y, focal_length, height, unmodelled) if unmodelled else None
    result = Resection(len(x), focal_length, height, sd, K,
                       None if closed is None else sd ** 2 * closed, diff, c,
                       accuracy.normalised_resection_cofactor(Q, focal_length, height, c), leak,
                       tuple(accuracy.normalised_point(p, c) for p in at))
    if json:
        write_json(json, result.to_dict())
    return result
