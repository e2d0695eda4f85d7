"""The action of ``postcal predict resection``: read the image points of one vertical photo,
compute the covariance of its exterior orientation numerically and, for a layout symmetric
about both axes, by the closed form (13)-(15) (docs/method.md section 9), write the JSON."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ComputationError
from ..io.control import read_points
from ..io.writers import write_json
from ..stats import accuracy
from .solve import PathLike


@dataclass(frozen=True)
class Resection:
    """The a priori covariance of one photo's orientation (m, rad)."""

    n_points: int
    focal_length: float  # mm
    height: float  # m
    sd: float  # of an image coordinate, mm
    covariance: np.ndarray = field(repr=False)  # (6, 6), of accuracy.EO_NAMES
    closed_form: np.ndarray | None = field(default=None, repr=False)  # symmetric layouts only
    difference: float | None = None  # largest relative difference of the two cofactor matrices

    def to_dict(self) -> dict[str, Any]:
        """The JSON document (``--json``)."""
        out: dict[str, Any] = {"names": list(accuracy.EO_NAMES),
                               "units": ["m", "m", "m", "rad", "rad", "rad"],
                               "covariance": self.covariance.tolist(),
                               "sd": np.sqrt(np.diag(self.covariance)).tolist(),
                               "symmetric": self.closed_form is not None}
        if self.closed_form is not None:
            out["closed_form"] = self.closed_form.tolist()
            out["closed_form_difference"] = self.difference
        return out

    def summary(self, angle_unit: str = "mgon") -> str:
        """The printed sd (mm, ``angle_unit``) and correlations."""
        return accuracy.format_resection(self.covariance, self.n_points, self.focal_length,
                                         self.height, self.sd, self.difference, angle_unit)


def run(points: PathLike, focal_length: float, height: float, sd: float,
        json: PathLike | None = None) -> Resection:
    """The covariance of the orientation of a vertical photo at ``height`` (m) with camera
    constant ``focal_length`` (mm), image sd ``sd`` (mm); written to ``json`` if given."""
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
    result = Resection(len(x), focal_length, height, sd, K,
                       None if closed is None else sd ** 2 * closed, diff)
    if json:
        write_json(json, result.to_dict())
    return result
