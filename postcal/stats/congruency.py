"""The congruency F test: does a restricted fit (one parameter set for several groups) fit
as well as the full one?  The F statistic of one hypothesis, and the step-down tests of every
strip against the rest under a multiple-test control (docs/method.md section 8, congruency of
the strips).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..results.solution import FTest as FTest  # re-exported: the record of a test
from .distributions import f_sf
from .multitest import MULTIPLE_TESTS
from .normals import StackedNormals


def f_test(omega_h: float, omega: float, df1: int, df2: int, alpha: float) -> FTest:
    """F = ((Omega_H - Omega)/df1) / (Omega/df2) for a restricted fit Omega_H of a full fit Omega."""
    if df1 <= 0 or df2 <= 0 or omega <= 0:
        return FTest(None, df1, df2, None, alpha, None)
    F = max(omega_h - omega, 0.0) / df1 / (omega / df2)
    p = float(f_sf(F, df1, df2))  # P(F(df1, df2) > F)
    return FTest(float(F), df1, df2, p, alpha, bool(p >= alpha))


@dataclass(frozen=True)
class StepDown:
    """The outcome of the step-down congruency tests."""

    first: FTest  # the overall test of the first round (all strips tested)
    final: FTest  # the overall test of the last round (the strips not rejected)
    tests: dict[int, FTest]  # the last test of each strip, by its position among those tested
    rejected: list[int]  # positions of the rejected strips, in the order of rejection


def step_down(fits: StackedNormals, n: int, k: int, alpha: float, procedure: str,
              control: dict[str, Any]) -> StepDown:
    """Test the ``n`` strips of ``fits``, reject the least congruent one if its adjusted p is
    below alpha, and test again without it, until none is rejected or two are left (rounds
    counted in ``control``)."""
    omega_s = fits.residual_ss()  # each strip with its own set
    current = np.arange(n)
    tests: dict[int, FTest] = {}
    rejected: list[int] = []
    first = None
    while True:
        control["rounds"] += 1
        final, round_tests = strip_tests(fits.take(current), omega_s[current], k, alpha, procedure)
        first = final if first is None else first
        for pos, t in zip(current, round_tests):
            tests[int(pos)] = t
        p_adj = np.array([t.p_adjusted if t.p_adjusted is not None else 1.0 for t in round_tests])
        # one strip per round, the least congruent: an incongruent strip pulls the solution of
        # the rest of every other strip, which would make clean strips look incongruent with it
        # (with two strips left, each against the other is one and the same test)
        worst = int(np.argmin(p_adj)) if p_adj.size else -1
        if worst < 0 or p_adj[worst] >= alpha or current.size <= 2:
            return StepDown(first, final, tests, rejected)
        rejected.append(int(current[worst]))
        current = np.delete(current, worst)


def strip_tests(fits: StackedNormals, omega_s: np.ndarray, k: int, alpha: float,
                procedure: str) -> tuple[FTest, list[FTest]]:
    """One round of congruency tests of the strips stacked in ``fits`` (each determining the k
    common parameters), ``omega_s`` their residual sums with their own sets.

    Overall: F = ((Omega_c - sum Omega_s) / ((S - 1) k)) / (sum Omega_s / sum (n_s - k)).
    Strip s against the rest r (all other strips sharing one set, fitted on total - s):
    F_s = ((Omega_c - Omega_s - Omega_r) / k) / ((Omega_s + Omega_r) / (n_s - k + n_r - k)),
    p_s = P(F(k, df2) > F_s), adjusted over the strips by ``procedure``; with two strips
    the two tests are the overall test itself, and their p is not adjusted.
    """
    S = omega_s.size
    if S == 0:
        return f_test(0, 0, 0, 0, alpha), []
    tot = fits.total()
    omega_c = float(tot.residual_ss()[0])
    dof_s = fits.n_obs - k
    overall = f_test(omega_c, float(omega_s.sum()), (S - 1) * k, int(dof_s.sum()), alpha)
    if S < 2 or k == 0:
        return overall, [f_test(0, 0, k, 0, alpha) for _ in range(S)]
    rest = fits.minus(tot)
    omega_r = rest.residual_ss()
    om = omega_s + omega_r
    df2 = dof_s + rest.n_obs - k
    valid = (om > 0) & (df2 > 0)
    F = np.zeros(S)
    F[valid] = np.maximum(omega_c - om[valid], 0.0) / k / (om[valid] / df2[valid])
    p = np.ones(S)
    p[valid] = f_sf(F[valid], k, df2[valid])
    adj = np.ones(S)
    # two strips: each against the rest is one and the same test (the overall one), a family of
    # one, not two tests to adjust for
    adj[valid] = p[valid] if S == 2 else MULTIPLE_TESTS[procedure](p[valid])
    out = [FTest(float(F[j]), k, int(df2[j]), float(p[j]), alpha, bool(adj[j] >= alpha),
                 float(adj[j])) if valid[j] else f_test(0, 0, k, int(df2[j]), alpha)
           for j in range(S)]
    return overall, out
