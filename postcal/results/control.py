"""Typed records of the data snooping of the control (:mod:`postcal.adjustment.control_tests`,
docs/method.md section 6.5): the points rejected and the test of one adjustment.

As the records of :mod:`postcal.results.records`, each has ``to_dict()`` (its form in report.json)
and ``from_dict()`` (read back from a report); the result objects of :mod:`postcal.results`
carry them, the adjustment builds them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .messages import Diagnostic
from .records import XYZ, as_xyz

__all__ = ["ControlPoint", "ControlTests"]



def _nan_list(v: XYZ) -> list[float | None]:
    return [None if not np.isfinite(x) else float(x) for x in v]


def _nan_tuple(v: Any) -> XYZ:
    a = [np.nan if x is None else float(x) for x in v]
    return a[0], a[1], a[2]


@dataclass(frozen=True)
class ControlPoint:
    """A control point rejected by the test (or the largest |w| of those kept)."""

    point: str
    reference: XYZ  # control.csv coordinates, m
    residual: XYZ  # adjusted - reference at the test, m (NaN: coordinate not controlled)
    redundancy: XYZ  # redundancy numbers of the controlled coordinates (NaN: not controlled)
    normalised_residual: float  # largest |w| of its coordinates
    mdb: XYZ  # minimal detectable blunder of each controlled coordinate, m
    round: int  # test round that rejected it (1 = first)
    error_after: XYZ | None = None  # adjusted (without it as control) - reference, m

    def to_dict(self) -> dict[str, Any]:
        return {"point": self.point, "reference": list(self.reference),
                "residual": _nan_list(self.residual), "redundancy": _nan_list(self.redundancy),
                "normalised_residual": self.normalised_residual, "mdb": _nan_list(self.mdb),
                "round": self.round,
                "error_after": None if self.error_after is None else _nan_list(self.error_after)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ControlPoint:
        e = d.get("error_after")
        return cls(str(d["point"]), _nan_tuple(d["reference"]), _nan_tuple(d["residual"]),
                   _nan_tuple(d["redundancy"]), float(d["normalised_residual"]),
                   _nan_tuple(d["mdb"]), int(d["round"]), None if e is None else _nan_tuple(e))


@dataclass(frozen=True)
class ControlTests:
    """The data snooping of the control of one adjustment."""

    source: str  # the control file
    adjustment: str  # "self-calibrating" (rigorous solve) or "plain" (postcal adjust)
    alpha0: float  # level of the test of one point
    critical_w: dict[str, float]  # critical |w| by controlled coordinates of a point (1, 2, 3)
    sigma0: float | None  # a posteriori sd of unit weight of the last test
    tested: int  # control points tested
    untestable: tuple[str, ...]  # points whose redundancy is ~ 0 (a blunder there is absorbed)
    rejected: tuple[ControlPoint, ...] = ()
    largest_kept: ControlPoint | None = None
    mdb_m: dict[str, float | None] = field(default_factory=dict)  # median MDB per axis, m
    # what the test found to say (points rejected, points failing but kept), in order; in
    # report.json among the warnings, not here
    diagnostics: tuple[Diagnostic, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "adjustment": self.adjustment, "alpha0": self.alpha0,
                "critical_w": dict(self.critical_w), "sigma0": self.sigma0,
                "tested": self.tested, "untestable": list(self.untestable),
                "rejected": [p.to_dict() for p in self.rejected],
                "largest_kept": None if self.largest_kept is None else self.largest_kept.to_dict(),
                "mdb_m": dict(self.mdb_m)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ControlTests:
        k = d.get("largest_kept")
        return cls(str(d["source"]), str(d["adjustment"]), float(d["alpha0"]),
                   {str(a): float(b) for a, b in d["critical_w"].items()}, d.get("sigma0"),
                   int(d["tested"]), tuple(d.get("untestable", ())),
                   tuple(ControlPoint.from_dict(p) for p in d.get("rejected", ())),
                   None if k is None else ControlPoint.from_dict(k), dict(d.get("mdb_m", {})))

    def with_errors(self, point_ids: np.ndarray, points: np.ndarray) -> ControlTests:
        """The rejected points with their error after the final adjustment (``points`` the
        adjusted coordinates of every block point ``point_ids``)."""
        index = {str(p): i for i, p in enumerate(point_ids)}
        out = []
        for p in self.rejected:
            i = index.get(p.point)
            err = None if i is None else as_xyz(points[i] - np.asarray(p.reference))
            out.append(ControlPoint(p.point, p.reference, p.residual, p.redundancy,
                                    p.normalised_residual, p.mdb, p.round, err))
        return replace(self, rejected=tuple(out))
