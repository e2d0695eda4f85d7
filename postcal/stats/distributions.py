"""Distributions and critical values: normal, Student's t, chi-square, F, and the critical
values of data snooping and of Baarda's reliability (docs/method.md section 8).
"""

from __future__ import annotations

import numpy as np

# scipy.special, not scipy.stats: the distribution functions are all we need, and importing
# scipy.stats costs 0.7 s on every start of the CLI
from scipy.special import chdtr, chdtrc, fdtrc, ndtri, stdtrit

from .multitest import sidak_level


def f_sf(F: np.ndarray, df1: np.ndarray | float, df2: np.ndarray | float) -> np.ndarray:
    """P(F(df1, df2) > F), vectorised."""
    p: np.ndarray = fdtrc(df1, df2, F)  # scipy.special has no stubs
    return p


def normal_critical(alpha: float) -> float:
    """Two-sided critical value of the standard normal: z with P(|N(0,1)| > z) = alpha."""
    return float(-ndtri(alpha / 2))


def t_critical(alpha: float, dof: int | float) -> float:
    """Two-sided critical value of Student's t: t with P(|t_dof| > t) = alpha."""
    return float(stdtrit(dof, 1.0 - alpha / 2))


def t_criticals(alpha: float, dof: np.ndarray) -> np.ndarray:
    """:func:`t_critical` of every dof of an array, vectorised."""
    t: np.ndarray = stdtrit(dof, 1.0 - alpha / 2)  # scipy.special has no stubs
    return t


def chi2_two_sided(omega: float, dof: int) -> float:
    """Two-sided p value of a chi-square statistic: 2 min(P(X <= omega), P(X >= omega))."""
    return float(min(1.0, 2.0 * min(chdtr(dof, omega), chdtrc(dof, omega))))


def snooping_critical_value(alpha0: float, group: int = 3) -> float:
    """Critical |w| of the snooping test of one group (tie pair) of ``group`` rows at level alpha0.

    The group is rejected if any of its normalised residuals exceeds k; with the Sidak rule the
    per-row level is alpha_r = 1 - (1 - alpha0)^(1/group) and k = Phi^-1(1 - alpha_r/2)
    (3.59 for alpha0 = 0.001 and 3 rows), so that a good pair is rejected with probability alpha0.
    """
    return normal_critical(sidak_level(alpha0, group))


def baarda_delta0(alpha0: float, beta0: float = 0.20) -> float:
    """Non-centrality of Baarda's B method: delta0 = Phi^-1(1 - alpha0/2) + Phi^-1(1 - beta0),
    the shift of a normalised residual that the two-sided test at level alpha0 detects with
    power 1 - beta0 (4.13 for alpha0 = 0.001, beta0 = 0.20)."""
    return float(-ndtri(alpha0 / 2) - ndtri(beta0))
