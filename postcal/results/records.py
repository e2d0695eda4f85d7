"""Typed records of a solution's statistics: the parameters and their status, the global test,
the blunders, the reliability and the variance components.

Each record has ``to_dict()`` (its form in report.json, described by
``postcal/schema/report.schema.json``) and ``from_dict()`` (the same record read back from a
report): the fitters build them, :class:`~postcal.results.solve_result.SolveResult` serialises them, and the
printed summary, the HTML page and the figures (:mod:`postcal.report.text`, :mod:`postcal.report.figures`)
read them back from report.json instead of looking up keys.  Units are in the field names or
comments: angles in rad, p terms in um, lengths in m, image coordinates in mm.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # for the annotation only: the records load no numpy
    import numpy as np

__all__ = ["Blunder", "ComponentsRecord", "GlobalTest", "ParameterResult", "Reliability",
           "SolutionRecord", "SolverRecord", "Status", "as_xyz", "parameters_from_dict"]

XYZ = tuple[float, float, float]


class Status(str, Enum):
    """What a named parameter is in one solution."""

    ESTIMATED = "estimated"  # an unknown of the solution, one row (phi1, pa2, ...)
    TIED = "tied"  # an unknown that stands for several rows held equal (pa13: pa1 = pa3)
    # an unknown whose value absorbs base parameters held at 0: it estimates a combination
    # (ParameterResult.estimand: phi2 + 0.57 mgon/um x (pa1 + pa3)), not the parameter alone
    COMBINED = "combined"
    DERIVED = "derived"  # computed from estimated ones: pd = (pa + pb)/2, ps = (pa - pb)/2
    # held at 0: not in an explicit parameter list, or removed by the t tests of
    # params auto-significant (its note says which)
    FIXED = "fixed"
    NOT_ESTIMABLE = "not_estimable"  # the data do not determine it: held at 0

    @property
    def has_value(self) -> bool:
        """True where the solution gives a value (estimated, tied or derived)."""
        return self in (Status.ESTIMATED, Status.TIED, Status.COMBINED, Status.DERIVED)

    @property
    def is_unknown(self) -> bool:
        """True for the unknowns of the least-squares solution (estimated, tied or combined)."""
        return self in (Status.ESTIMATED, Status.TIED, Status.COMBINED)


@dataclass(frozen=True)
class ParameterResult:
    """One named parameter of one solution."""

    name: str
    value: float | None  # rad for angles, um for p terms; None when not estimated
    sigma: float | None  # standard deviation a posteriori, same unit
    unit: str  # "rad" or "um"
    status: Status
    note: str = ""  # why a number is missing, or how the value was derived
    significant: bool | None = None  # t test: |value/sigma| above the two-sided t quantile at alpha
    # combined: what the value estimates, in named terms and display units (the expectation
    # of the estimate when the base parameters held at 0 are not 0)
    estimand: str = ""
    absorbs: tuple[str, ...] = ()  # combined: the base parameters held at 0 that it absorbs

    @property
    def t_value(self) -> float | None:
        """value / sigma (None without both)."""
        if self.value is None or not self.sigma:
            return None
        return self.value / self.sigma

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"value": self.value, "sigma": self.sigma, "unit": self.unit,
                               "status": self.status.value}
        if self.t_value is not None:
            out["t"] = self.t_value
            out["significant"] = self.significant
        if self.note:
            out["note"] = self.note
        if self.estimand:
            out["estimand"] = self.estimand
            out["absorbs"] = list(self.absorbs)
        return out

    @classmethod
    def from_dict(cls, name: str, d: Mapping[str, Any]) -> ParameterResult:
        return cls(name, d["value"], d["sigma"], d["unit"], Status(d["status"]),
                   d.get("note", ""), d.get("significant"), d.get("estimand", ""),
                   tuple(d.get("absorbs", ())))


def parameters_from_dict(d: Mapping[str, Mapping[str, Any]]) -> tuple[ParameterResult, ...]:
    """The parameter table of a report's solution, in its order."""
    return tuple(ParameterResult.from_dict(n, p) for n, p in d.items())


@dataclass(frozen=True)
class GlobalTest:
    """Two-sided chi-square test of a solution's v^T P v against its redundancy.

    Not applicable (``applicable`` False, ``passed`` None) where the variances were estimated
    from the same data: sigma0 is then 1 by construction.
    """

    applicable: bool
    passed: bool | None  # None: not applicable
    statistic: float | None = None  # Omega = v^T P v (dimensionless)
    dof: int | None = None  # degrees of freedom of Omega
    sigma0_ratio: float | None = None  # sqrt(Omega / dof): sigma0 against the a priori sd
    alpha: float | None = None  # level of the test
    p_value: float | None = None  # two-sided p of Omega / truncation
    truncation: float | None = None  # expected Omega/dof of clean data after the snooping
    reason: str = ""  # why the test is not applicable

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.statistic is not None:
            out.update(statistic=self.statistic, dof=self.dof, sigma0_ratio=self.sigma0_ratio,
                       alpha=self.alpha)
        out.update(p_value=self.p_value, passed=self.passed, applicable=self.applicable)
        if self.applicable:
            out["truncation"] = self.truncation
        else:
            out["reason"] = self.reason
        if self.statistic is None:
            out.pop("p_value")
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GlobalTest:
        return cls(bool(d.get("applicable", True)), d.get("passed"), d.get("statistic"),
                   d.get("dof"), d.get("sigma0_ratio"), d.get("alpha"), d.get("p_value"),
                   d.get("truncation"), d.get("reason", ""))

    @property
    def failed(self) -> bool:
        """True only for an applicable test that rejected."""
        return self.applicable and self.passed is False

    def summary(self) -> str:
        """One line: the verdict with chi2, dof and p, or why it does not apply."""
        if not self.applicable:
            return f"global test: not applicable ({self.reason})"
        verdict = "passed" if self.passed else "FAILED"
        return (f"global test: chi2 {self.statistic:.1f}, {self.dof} dof, p = {self.p_value:.2g}: "
                f"{verdict} at alpha {self.alpha} (sigma0 against the a priori sd)")


@dataclass(frozen=True)
class Blunder:
    """A tie pair rejected by data snooping (or down-weighted by robust reweighting)."""

    point: str
    models: tuple[str, str]  # [earlier, later] model
    residual: XYZ  # residual of DX, DY, DZ, m
    normalised_residual: float  # |w| of the test
    redundancy: XYZ  # redundancy numbers of DX, DY, DZ (robust reweighting: the weights)
    found_in: str  # the solution that rejected it; rigorous: whether its points left

    @property
    def kept(self) -> bool:
        """Rigorous method: rejected, but its point stays in the adjustment (its models need it)."""
        return "kept in" in self.found_in

    @property
    def solution(self) -> str:
        """The solution that rejected it, without the rigorous method's remark."""
        return self.found_in.split(" (")[0]

    def to_dict(self) -> dict[str, Any]:
        return {"point": self.point, "models": list(self.models), "residual": list(self.residual),
                "normalised_residual": self.normalised_residual,
                "redundancy": list(self.redundancy), "found_in": self.found_in}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Blunder:
        a, b = d["models"]
        return cls(str(d["point"]), (str(a), str(b)), as_xyz(d["residual"]),
                   float(d["normalised_residual"]), as_xyz(d["redundancy"]), str(d["found_in"]))


def as_xyz(v: Sequence[float] | np.ndarray) -> XYZ:
    """X, Y, Z of a 3-vector as floats."""
    return float(v[0]), float(v[1]), float(v[2])


@dataclass(frozen=True)
class Reliability:
    """Redundancy numbers and minimal detectable blunders of the tie pairs of a solution."""

    delta0: float  # non-centrality of the test (Baarda)
    alpha_row: float  # level of the test of one row (Sidak over the 3 rows of a pair)
    beta0: float  # power 1 - beta0 for the minimal detectable blunder
    critical_w: float  # critical |w| of the snooping
    sigma0: float  # a posteriori sd of unit weight of the snooping
    pairs: int  # tie pairs tested
    redundancy: Mapping[str, float]  # mean, min, max of the redundancy numbers
    mdb_m: Mapping[str, Mapping[str, float]]  # per axis x, y, z: median and max, m
    undetectable: int  # pairs with a redundancy number ~ 0
    per_pair: Mapping[str, list[Any]] | None = None  # up to 10,000 pairs: index, redundancy, mdb

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "delta0": self.delta0, "alpha_row": self.alpha_row, "beta0": self.beta0,
            "critical_w": self.critical_w, "sigma0": self.sigma0, "pairs": self.pairs,
            "redundancy": dict(self.redundancy),
            "mdb_m": {k: dict(v) for k, v in self.mdb_m.items()},
            "undetectable": self.undetectable}
        if self.per_pair is not None:
            out["per_pair"] = dict(self.per_pair)
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Reliability:
        return cls(d["delta0"], d["alpha_row"], d["beta0"], d["critical_w"], d["sigma0"],
                   d["pairs"], d["redundancy"], d["mdb_m"], d["undetectable"], d.get("per_pair"))

    def summary(self) -> str:
        """One line: redundancy, median MDB per axis (mm), undetectable pairs."""
        m = self.mdb_m
        mdb = "  ".join(f"{k} {1000 * m[k]['median']:.0f}" for k in "xyz") if m else "-"
        n = self.undetectable
        return (f"reliability: redundancy mean {self.redundancy['mean']:.2f}, min "
                f"{self.redundancy['min']:.2f}; minimal detectable blunder, median (mm): {mdb}; "
                f"{n} {'pair' if n == 1 else 'pairs'} where a blunder is undetectable")


# the keys of each kind of components record in report.json, in order
_COMPONENT_KEYS = {
    "direct": ("snooping_truncation", "xy", "z", "sd_xy_m", "sd_z_m", "sd_xy_m_sd", "sd_z_m_sd",
               "variance_factor", "variance_factor_sd", "redundancy"),
    "pooled": ("xy", "z", "sd_xy_m", "sd_z_m", "pooled_from", "redundancy"),
    "rigorous": ("method", "estimated", "held", "iterations", "redundancy", "sd_xy_m",
                 "sd_xy_m_sd", "sd_z_m", "sd_z_m_sd", "xy", "z"),
}


@dataclass(frozen=True)
class ComponentsRecord:
    """Variance components of one solution: the sd of a model coordinate, with its precision.

    ``kind``: "direct" (one solution's DX/DY and DZ factors), "pooled" (the direct method's
    factors pooled over the strips, for the congruency tests) or "rigorous" (the model
    coordinates and the image coordinates, estimated with the adjustment).
    """

    kind: str
    sd_xy_m: float  # sd of one model coordinate X, Y, m
    sd_z_m: float  # sd of one model coordinate Z, m
    xy: float  # factor of the planimetric sd against its a priori (starting) value
    z: float  # factor of the height sd
    redundancy: Mapping[str, float]  # (effective) redundancy of each component
    sd_xy_m_sd: float | None = None  # sd of sd_xy_m, m (None: not estimated)
    sd_z_m_sd: float | None = None  # sd of sd_z_m, m
    image_sd_mm: float | None = None  # sd of an image coordinate, mm (where it is modelled)
    image_sd_mm_sd: float | None = None  # its sd, mm
    estimated: tuple[str, ...] = ("xy", "z")  # the components estimated from the data
    held: tuple[str, ...] = ()  # estimated but not significant: held at their floor
    method: str = ""  # rigorous: the estimator
    iterations: int | None = None  # rigorous: iterations of the estimator
    snooping_truncation: float | None = None  # direct: mean square kept by the snooping
    variance_factor: Mapping[str, float] | None = None  # direct: s^2 per component
    variance_factor_sd: Mapping[str, float] | None = None  # direct: sd of s^2
    pooled_from: str = ""  # pooled: which solutions

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k in _COMPONENT_KEYS[self.kind]:
            v = getattr(self, k)
            out[k] = list(v) if isinstance(v, tuple) else dict(v) if isinstance(v, Mapping) else v
        if self.kind in ("rigorous", "direct") and self.image_sd_mm is not None:
            out.update(image_sd_mm=self.image_sd_mm, image_sd_mm_sd=self.image_sd_mm_sd)
        if self.kind == "direct" and self.image_sd_mm is not None:
            out.update(estimated=list(self.estimated), held=list(self.held))
        if self.kind == "pooled" and self.image_sd_mm is not None:
            out.update(image_sd_mm=self.image_sd_mm)
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ComponentsRecord:
        kind = "rigorous" if "method" in d else "pooled" if "pooled_from" in d else "direct"
        given = {k: d[k] for k in _COMPONENT_KEYS[kind] if k in d}
        for k in ("estimated", "held"):
            if k in given:
                given[k] = tuple(given[k])
        if "image_sd_mm" in d:
            given.update(image_sd_mm=d["image_sd_mm"], image_sd_mm_sd=d.get("image_sd_mm_sd"))
        for k in ("estimated", "held"):
            if k in d and k not in given:
                given[k] = tuple(d[k])
        return cls(kind=kind, **given)

    def summary(self) -> str:
        """One line: each estimated component with its sd, or why it has none."""
        def part(name: str, label: str, value: float, sd: float | None, fmt: str,
                 unit: str) -> str:
            pm = (f" +- {sd:.2g}" if sd and name in self.estimated and name not in self.held
                  else "")
            why = (" (not significant: held at its floor)" if name in self.held
                   else " (given)" if name not in self.estimated else "")
            return f"{label} {value:{fmt}}{pm} {unit}{why}"

        def mm(v: float | None) -> float | None:
            return None if v is None else 1000 * v

        parts = [part("xy", "sd of a model coordinate X, Y", 1000 * self.sd_xy_m,
                      mm(self.sd_xy_m_sd), ".1f", "mm"),
                 part("z", "Z", 1000 * self.sd_z_m, mm(self.sd_z_m_sd), ".1f", "mm")]
        if self.image_sd_mm is not None:
            parts.append(part("image", "image coordinate (through the relative orientation)",
                              1000 * self.image_sd_mm, mm(self.image_sd_mm_sd), ".2f", "um"))
        return ("[[Variance components]] " + ", ".join(parts)
                + "; the solutions are weighted with them")


@dataclass(frozen=True)
class SolutionRecord:
    """A solution (a strip or the block) as report.json gives it."""

    parameters: tuple[ParameterResult, ...]
    sigma0: float | None  # a posteriori sd of unit weight
    dof: int  # degrees of freedom
    observations: int  # scalar observations
    tie_pairs: int
    rms_before: Mapping[str, float]  # discrepancy RMS x, y, z before the correction, m
    rms_after: Mapping[str, float]  # the same after, m
    global_test: GlobalTest | None = None
    correlations: Mapping[str, Any] = field(default_factory=dict)  # names, matrix
    estimability: Mapping[str, Any] | None = None  # rank, relative singular values
    message: str = ""  # why there is no estimate

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SolutionRecord:
        g = d.get("global_test")
        return cls(parameters_from_dict(d["parameters"]), d["sigma0"], d["dof"],
                   d["observations"], d["tie_pairs"], d["rms_before"], d["rms_after"],
                   None if g is None else GlobalTest.from_dict(g), d.get("correlations", {}),
                   d.get("estimability"), d.get("message", ""))

    def parameter(self, name: str) -> ParameterResult | None:
        """The named parameter, None if the solution does not list it."""
        return next((p for p in self.parameters if p.name == name), None)

    @property
    def unknowns(self) -> list[str]:
        """Names of the estimated and tied parameters (not the derived ones)."""
        return [p.name for p in self.parameters if p.status.is_unknown]


@dataclass(frozen=True)
class SolverRecord:
    """The solver of the block-wide systems of a rigorous solve: report.json's ``solver``.

    The reduced model system (7 unknowns per model, 12 where the image noise gives each model
    its RO error) is factorised by :mod:`postcal.linalg.sparse`; this records how, for the largest
    system of the solve, and how many numeric factorisations the whole solve made (strips,
    variance-component sub-block, the block, the adjustments before and after).
    """

    library: str | None  # the library that factorised the largest system
    method: str | None  # postcal.linalg.sparse's method: "banded", "superlu", "cholmod" (None: none)
    ordering: str | None  # the fill- or band-reducing order of that system
    factorisations: int  # numeric factorisations of a reduced model system, all of the solve
    peak_unknowns: int  # unknowns of the largest system factorised
    bandwidth: int | None = None  # "banded": the band of the largest system, unknowns
    # each adjustment of the solve: (what, factorisations, iterations), in the order they ran
    adjustments: tuple[tuple[str, int, int], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"library": self.library, "method": self.method, "ordering": self.ordering,
                "factorisations": self.factorisations, "peak_unknowns": self.peak_unknowns,
                "bandwidth": self.bandwidth,
                "adjustments": [{"adjustment": a, "factorisations": f, "iterations": i}
                                for a, f, i in self.adjustments]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SolverRecord:
        adj = tuple((str(a.get("adjustment", "")), int(a.get("factorisations", 0)),
                     int(a.get("iterations", 0))) for a in d.get("adjustments") or ())
        return cls(d.get("library"), d.get("method"), d.get("ordering"),
                   int(d.get("factorisations", 0)), int(d.get("peak_unknowns", 0)),
                   d.get("bandwidth"), adj)

    def summary(self) -> str:
        """One line: the largest system and how it was solved."""
        if self.method is None:
            return "solver: no model system was factorised"
        band = f", band {self.bandwidth}" if self.bandwidth is not None else ""
        many = "factorisation" if self.factorisations == 1 else "factorisations"
        return (f"solver: {self.library} ({self.method}; {self.ordering}), "
                f"{self.factorisations} {many}, largest system "
                f"{self.peak_unknowns:,} unknowns{band}")
