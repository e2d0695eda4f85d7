"""The records of a least-squares solution: the estimate of named parameters
(:class:`Estimate`), an F test (:class:`FTest`), the solution of one group of tie pairs (a strip
or the block, :class:`Solution`) and the congruency tests of the strips (:class:`Congruency`).

Frozen dataclasses with named, unit-bearing fields and ``to_dict()`` (their form in report.json:
angles in rad, p in um, lengths in m); no rendering here (:mod:`postcal.report.text` renders
them).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.parameters import FloatArray, Parameterisation
from .records import GlobalTest, ParameterResult

__all__ = ["Congruency", "Estimate", "FTest", "Solution"]


@dataclass(frozen=True)
class Estimate:
    """Least-squares estimate of named parameters from one set of normal equations."""

    param: Parameterisation  # the named parameters and their T matrix
    values: np.ndarray  # (k,) estimates (minimum-norm where not estimable)
    cofactor: np.ndarray  # (k, k) Q = N_T^+ (pseudo-inverse on the estimable subspace)
    estimable: np.ndarray  # (k,) bool: the parameter is determined by the data
    rank: int  # number of determined directions
    null_space: np.ndarray  # (k, k - rank) undetermined directions in parameter units (shares < 0.02 dropped)
    singular_values: np.ndarray  # relative singular values of the column-scaled design, ascending
    # (k,) how well each parameter is determined: 1 / sqrt(top (S^+)_ii) of the scaled a priori
    # normals S (the singular value of the direction it lies in; 0 where not estimable)
    strength: np.ndarray | None = None

    @property
    def base_values(self) -> np.ndarray:
        """Base parameter vector u_base = T u (used for corrections)."""
        u: FloatArray = self.param.T @ self.values
        return u


@dataclass(frozen=True)
class FTest:
    """F test of a hypothesis that removes ``df1`` parameters, against ``df2`` residual dof."""

    F: float | None  # test statistic (None when there is no residual scatter to test against)
    df1: int
    df2: int
    p_value: float | None
    alpha: float
    passed: bool | None  # True: the hypothesis of congruency is kept
    # p value adjusted for multiplicity (one test of a family, e.g. each strip against the rest);
    # ``passed`` then compares it, not ``p_value``, with ``alpha``
    p_adjusted: float | None = None

    def to_dict(self) -> dict[str, Any]:
        out = {"F": self.F, "df1": self.df1, "df2": self.df2, "p_value": self.p_value,
               "alpha": self.alpha, "congruent": self.passed}
        if self.p_adjusted is not None:
            out["p_adjusted"] = self.p_adjusted
        return out


@dataclass(frozen=True)
class Solution:
    """A least-squares solution of one group of tie pairs (a strip or the block)."""

    label: str  # "block" or the strip id
    estimate: Estimate | None  # None when nothing is estimable
    parameters: tuple[ParameterResult, ...]
    sigma0: float | None  # a posteriori sd of unit weight (None without redundancy)
    dof: int  # degrees of freedom (observations - determined directions)
    n_obs: int  # scalar observations (3 per tie pair)
    n_pairs: int  # tie pairs
    rms_before: tuple[float, float, float]  # discrepancy RMS in X, Y, Z before correction, m
    rms_after: tuple[float, float, float]  # the same after correction (residuals), m
    strips: tuple[str, ...] = ()  # strips whose pairs entered
    message: str = ""  # why there is no estimate
    global_test: GlobalTest | None = None  # chi-square test of sigma0 against the a priori sd (=1)

    def parameter(self, name: str) -> ParameterResult:
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(name)

    @property
    def values(self) -> dict[str, float]:
        """Estimated values by name (rad, um)."""
        return {p.name: p.value for p in self.parameters
                if p.status.has_value and p.value is not None}  # has_value: always a value

    def correlations(self) -> tuple[tuple[str, ...], np.ndarray]:
        """Names and correlation matrix of the estimated (named) parameters."""
        est = self.estimate
        if est is None:
            return (), np.zeros((0, 0))
        if est.estimable.all():  # the rule: no subset to take
            Q, names = est.cofactor, est.param.names
        else:
            keep = np.flatnonzero(est.estimable)
            Q = est.cofactor[np.ix_(keep, keep)]
            names = tuple(est.param.names[i] for i in keep)
        s = np.sqrt(np.diag(Q))
        return names, Q / np.outer(s, s)

    def to_dict(self) -> dict[str, Any]:
        names, C = self.correlations()
        out: dict[str, Any] = {
            "parameters": {p.name: p.to_dict() for p in self.parameters},
            "sigma0": self.sigma0, "dof": self.dof, "observations": self.n_obs,
            "tie_pairs": self.n_pairs,
            "rms_before": dict(zip("xyz", self.rms_before)),
            "rms_after": dict(zip("xyz", self.rms_after)),
            "correlations": {"names": list(names), "matrix": np.round(C, 6).tolist()},
        }
        if self.estimate is not None:
            out["estimability"] = {
                "rank": self.estimate.rank,
                "relative_singular_values": [float(f"{v:.4g}") for v in self.estimate.singular_values],
            }
        if self.global_test is not None:
            out["global_test"] = self.global_test.to_dict()
        if self.strips:
            out["strips"] = list(self.strips)
        if self.message:
            out["message"] = self.message
        return out

@dataclass(frozen=True)
class Congruency:
    """F tests of one common parameter set against strip-wise sets (same-strip pairs)."""

    parameters: tuple[str, ...]  # the common set tested
    tested: tuple[str, ...]  # strips in the test
    excluded: dict[str, str]  # strips left out, with the reason
    overall: FTest  # all strips share one set
    per_strip: dict[str, FTest]  # each strip against the rest (sharing one set)
    rejected: tuple[str, ...]  # strips rejected, round by round, least congruent first
    final: FTest  # overall test of the strips that remain
    used: tuple[str, ...]  # strips whose pairs enter the block-wide solution
    # the multiple-test control of the per-strip tests: procedure, alpha, what it controls, rounds
    control: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"parameters": list(self.parameters), "strips_tested": list(self.tested),
                "excluded": dict(self.excluded), "overall": self.overall.to_dict(),
                "strips": {k: v.to_dict() for k, v in self.per_strip.items()},
                "rejected": list(self.rejected), "final": self.final.to_dict(),
                "strips_used": list(self.used), "multiple_testing": dict(self.control)}
