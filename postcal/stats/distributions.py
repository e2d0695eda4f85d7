"""Distributions and critical values: normal, Student's t, chi-square, F, and the critical
values of data snooping and of Baarda's reliability (docs/method.md section 8).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

# not scipy: its import (0.15-0.2 s) would be most of the statistics' cost of a direct solve
from .multitest import sidak_level
from .special import beta_inc, gamma_inc, normal_quantile, t_upper_quantile


def f_sf(F: np.ndarray | float, df1: np.ndarray | float, df2: np.ndarray | float) -> np.ndarray:
    """P(F(df1, df2) > F), vectorised: I_w(df2 / 2, df1 / 2) with w = df2 / (df2 + df1 F)
    (1 - w from its own formula, for the tail of large df2)."""
    F, df1, df2 = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (F, df1, df2)))
    den = df2 + df1 * F
    p, _ = beta_inc(df2 / 2, df1 / 2, df2 / den, df1 * F / den)
    out: np.ndarray = np.where(F > 0, p, 1.0).reshape(F.shape)
    return out


def normal_critical(alpha: float) -> float:
    """Two-sided critical value of the standard normal: z with P(|N(0,1)| > z) = alpha."""
    return float(-normal_quantile(alpha / 2))


@lru_cache(maxsize=4096)
def t_critical(alpha: float, dof: int | float) -> float:
    """Two-sided critical value of Student's t: t with P(|t_dof| > t) = alpha (cached: the
    solutions of one block share few dof)."""
    return float(t_upper_quantile(np.array([float(dof)]), alpha / 2)[0])


def t_criticals(alpha: float, dof: np.ndarray) -> np.ndarray:
    """:func:`t_critical` of every dof of an array, vectorised (each distinct dof once)."""
    values, inverse = np.unique(np.asarray(dof, dtype=float), return_inverse=True)
    t: np.ndarray = t_upper_quantile(values, alpha / 2)[inverse.reshape(-1)]
    return t.reshape(np.shape(dof))


def chi2_two_sided(omega: float, dof: int) -> float:
    """Two-sided p value of a chi-square statistic: 2 min(P(X <= omega), P(X >= omega))."""
    return float(chi2_two_sided_many(np.array([omega]), np.array([dof]))[0])


def chi2_two_sided_many(omega: np.ndarray, dof: np.ndarray) -> np.ndarray:
    """:func:`chi2_two_sided` of arrays (dof > 0), vectorised: P and Q = 1 - P the regularised
    incomplete gamma functions of dof / 2 at omega / 2."""
    P, Q = gamma_inc(np.asarray(dof, dtype=float) / 2, np.maximum(np.asarray(omega, dtype=float), 0.0) / 2)
    out: np.ndarray = np.minimum(1.0, 2.0 * np.minimum(P, Q))
    return out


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
    return float(-normal_quantile(alpha0 / 2) - normal_quantile(beta0))
