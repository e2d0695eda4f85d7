"""The statistical tests of a post-calibration.

- :func:`global_test`: the chi-square test of a solution's v^T P v against its redundancy;
- :func:`congruency`: do the strips share one parameter set (F tests, under a multiple-test
  control, :func:`postcal.stats.congruency.strip_tests`)?
- :func:`truncation`: the mean square that the snooping of the direct method keeps.

The reliability of the tie pairs is :func:`postcal.stats.snooping.reliability`.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from ..config import Config
from ..results.records import GlobalTest
from ..results.solution import Congruency
from ..stats.congruency import f_test, step_down
from ..stats.distributions import chi2_two_sided, chi2_two_sided_many
from ..stats.estimability import stacked_rank
from ..stats.normals import Normals, StackedNormals
from ..stats.snooping import snooping_truncation
from .selection import Setup, choose

__all__ = ["congruency", "global_test", "global_tests", "truncation", "variance_estimated"]


def truncation(cfg: Config, method: str) -> float:
    """Mean square of the residuals of clean data kept by the snooping of the direct method
    (1 where nothing is snooped or the residuals are not those of the snooped pairs)."""
    est = cfg.estimation
    if method != "direct" or not est.snooping or est.robust != "none":
        return 1.0
    return snooping_truncation(est.snooping_alpha, 3)


def variance_estimated(cfg: Config) -> bool:
    """True where the sd of the model coordinates are not given (estimated as variance
    components): sigma0 then says nothing about them."""
    return cfg.model.sd_xy is None or cfg.model.sd_z is None


def global_test(omega: float, dof: int, alpha: float, estimated: bool = False,
                truncation: float = 1.0) -> GlobalTest | None:
    """Two-sided chi-square test of v^T P v against its expectation dof (a priori sd of unit
    weight 1): p = 2 min(P(chi2_dof <= X), P(chi2_dof >= X)) with X = Omega / tau, failed if
    p < alpha (too small a sigma0 fails as well as too large a one).

    tau (``truncation``) is the mean square of the residuals that data snooping keeps of clean
    data (:func:`~postcal.stats.snooping.snooping_truncation`, 0.9954 at snooping_alpha 0.001; 1
    without snooping): the pairs it removes as false alarms are the largest, and on 10^5
    observations the 0.5 % they take from Omega would fail the test of correct sd.

    Not applicable where the variances were estimated (``estimated``): then Omega/dof = 1 by
    construction, and the test is reported as such (``passed`` None), never as failed.
    """
    if dof <= 0:
        return None
    test = GlobalTest(True, None, float(omega), int(dof), float(np.sqrt(omega / dof)), alpha)
    if estimated:
        return replace(test, applicable=False,
                       reason="the variance was estimated: variance components of the model "
                              "coordinates, sigma0 = 1 by construction")
    p = chi2_two_sided(omega / truncation, dof)
    return replace(test, passed=bool(p >= alpha), p_value=p, truncation=truncation)


def global_tests(omega: np.ndarray, dof: np.ndarray, alpha: float, estimated: bool = False,
                 truncation: float = 1.0) -> list[GlobalTest | None]:
    """:func:`global_test` of many solutions (``omega``, ``dof`` arrays), the p values in one
    vectorised evaluation."""
    if estimated:
        return [global_test(o, d, alpha, True, truncation) for o, d in zip(omega.tolist(), dof.tolist())]
    ok = dof > 0
    p = np.ones(dof.size)
    if ok.any():
        p[ok] = chi2_two_sided_many(omega[ok] / truncation, dof[ok])
    return [GlobalTest(True, bool(pv >= alpha), float(o), int(d), float(np.sqrt(o / d)), alpha,
                       pv, truncation) if d > 0 else None
            for o, d, pv in zip(omega.tolist(), dof.tolist(), p.tolist())]


def congruency(strip_ids: np.ndarray, strip_neq: dict[int, Normals],
               setup: Setup) -> Congruency:
    """F tests of congruency: one common set for all strips (overall), and each strip against the
    rest, decided under a multiple-test control so that the error rate holds however many strips
    there are.

    Each strip s is tested against the others sharing one set
    (:func:`~postcal.stats.congruency.strip_tests`); the p values of the strips tested are
    adjusted by ``estimation.strip_tests`` (Holm: family-wise error rate alpha; fdr:
    Benjamini-Hochberg, false discovery rate alpha); the strip of smallest p is rejected if its
    adjusted p is below alpha, and the tests are repeated on the strips that
    remain (a step-down: the rejected strip no longer pulls the solution of the rest) until none
    is rejected; at least two strips remain.  Everything runs on the normal equations: the rest
    is the total minus the strip, and the k x k systems of all strips are solved in one batch
    (O(strips) per round).
    """
    cfg = setup.config
    alpha = cfg.estimation.alpha
    procedure = cfg.estimation.strip_tests
    control: dict[str, Any] = {"procedure": procedure, "alpha": alpha,
               "controls": ("family-wise error rate (Holm step-down)" if procedure == "holm"
                            else "false discovery rate (Benjamini-Hochberg)"),
               "rounds": 0}
    zero = Normals(np.zeros(()), np.zeros(()), 0.0, 0)  # broadcasts to any K
    total = sum(strip_neq.values(), start=zero) if strip_neq else None
    if total is None or total.n_obs == 0:
        none = f_test(0, 0, 0, 0, alpha)
        return Congruency((), (), {}, none, {}, (), none, tuple(strip_ids), control)
    common = choose(total, setup)
    k = len(common.names)
    order = list(strip_neq)
    groups = [strip_neq[s] for s in order]
    stack = StackedNormals.of(groups, common)
    rank = (stacked_rank(groups, common, setup.focal_length, setup.tolerance) if k
            else np.zeros(len(order), dtype=int))
    ok = (stack.n_obs > k) & (rank >= k)
    excluded = {strip_ids[s]: "cannot determine the common parameter set on its own"
                for s, good in zip(order, ok) if not good}
    tested = [s for s, good in zip(order, ok) if good]
    steps = step_down(stack.take(ok), len(tested), k, alpha, procedure, control)
    per_strip = {strip_ids[tested[pos]]: t for pos, t in sorted(steps.tests.items())}
    rejected = [strip_ids[tested[pos]] for pos in steps.rejected]
    if cfg.estimation.block_from == "all":
        used = tuple(strip_ids)
    else:
        # the strips not congruent as a whole with none rejected: a diagnostic of the solve
        # (postcal.fit.findings)
        used = tuple(s for s in strip_ids if s not in rejected)
    return Congruency(common.names, tuple(strip_ids[s] for s in tested), excluded, steps.first,
                      per_strip, tuple(rejected), steps.final, used, control)
