"""The special functions of postcal.stats.special against scipy.special (the functions postcal
used before), where postcal evaluates them: p values of chi-square and F tests up to 10^7
degrees of freedom, Student's t quantiles of the parameter tests, the normal quantiles of the
snooping and reliability levels."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.special as sc

from postcal.stats import distributions as dist
from postcal.stats import special


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def test_normal_cdf_and_quantile():
    for x in (-8.0, -3.0, -0.1, 0.0, 0.7, 3.59, 8.0):
        assert special.normal_cdf(x) == pytest.approx(float(sc.ndtr(x)), rel=2e-14, abs=1e-300)
    for p in (1e-12, 5e-7, 5e-4, 0.025, 0.2, 0.5, 0.9):
        assert special.normal_quantile(p) == pytest.approx(float(sc.ndtri(p)), rel=1e-14)


@pytest.mark.parametrize("dof", [1, 3, 10, 100, 900, 10_000, 100_000])
def test_chi2_tails(dof):
    """Both tails of chi-square near and away from the mean (the global test's omega)."""
    x = dof * np.array([0.5, 0.9, 0.99, 1.0, 1.01, 1.1, 2.0]) if dof < 1000 else \
        dof + np.sqrt(2 * dof) * np.array([-5, -2, -0.5, 0, 0.5, 2, 5])
    P, Q = special.gamma_inc(dof / 2, x / 2)
    assert _rel(P, sc.chdtr(dof, x)) < 1e-12
    assert _rel(Q, sc.chdtrc(dof, x)) < 1e-12
    two = [dist.chi2_two_sided(float(o), dof) for o in x]
    ref = np.minimum(1.0, 2 * np.minimum(sc.chdtr(dof, x), sc.chdtrc(dof, x)))
    assert _rel(two, ref) < 1e-12
    np.testing.assert_array_equal(dist.chi2_two_sided_many(x, np.full(x.size, dof)), two)


# P(chi2_dof <= dof + k sqrt(2 dof)) for k = -5, -2, 0, 2, 5, by the power series in 40-digit
# arithmetic (mpmath): the blocks of 1,000,000 models have 10^7 degrees of freedom, where
# scipy.special.chdtr is 0.7 % off at k = -5 (2.7944e-7 for 2.8147e-7)
CHI2_LARGE = {
    1_000_000: (2.7023027943305857618e-7, 0.022673723258327192028, 0.50018806319660550048,
                0.97717356734344274572, 0.99999969611929522441),
    10_400_000: (2.814745046881038368e-7, 0.022726450153395505583, 0.50005831592110675498,
                 0.97722619663991102256, 0.9999997080936888459),
}


@pytest.mark.parametrize("dof", sorted(CHI2_LARGE))
def test_chi2_tails_of_millions_of_dof(dof):
    x = dof + np.sqrt(2.0 * dof) * np.array([-5.0, -2.0, 0.0, 2.0, 5.0])
    P, Q = special.gamma_inc(dof / 2, x / 2)
    want = np.array(CHI2_LARGE[dof])
    assert _rel(P, want) < 1e-12
    assert _rel(Q[-2:], 1 - want[-2:]) < 1e-9  # the upper tail from its own fraction


@pytest.mark.parametrize("df1, df2", [(1, 1), (3, 7), (7, 300), (21, 332), (7, 3_000_000),
                                      (693, 896_450), (70_000, 3_000_000), (9, 10_000_000)])
def test_f_survival(df1, df2):
    """P(F > f) of the congruency tests: a strip against the rest (k, dof of the block) and the
    overall test (hundreds of numerator dof).  The continued fraction of I_x(df2 / 2, df1 / 2)
    at x near 1 loses digits as sqrt(df2): 1e-10 at 10^5 to 10^6 dof, 1e-9 at 10^7 (scipy's
    Boost keeps 1e-15 there; the F statistics themselves carry 1e-8 of round-off at that
    size, docs/validation.md section 7)."""
    F = np.exp(np.linspace(-2.5, 2.5, 41)) if df1 < 100 else 1 + np.linspace(-0.03, 0.03, 41)
    ref = sc.fdtrc(df1, df2, F)
    ok = ref > 1e-300
    assert _rel(dist.f_sf(F, df1, df2)[ok], ref[ok]) < (1e-12 if df2 < 1e5 else
                                                        1e-10 if df2 < 2e6 else 1e-9)
    assert dist.f_sf(0.0, df1, df2) == 1.0


@pytest.mark.parametrize("alpha", [0.1, 0.05, 0.01, 0.001, 1e-6])
def test_t_quantiles(alpha):
    dof = np.array([1, 2, 3, 4, 5, 7, 10, 30, 100, 891, 9999, 10_000, 100_000, 10_000_000])
    t = dist.t_criticals(alpha, dof)
    assert _rel(t, sc.stdtrit(dof, 1 - alpha / 2)) < 1e-10
    assert dist.t_critical(alpha, 7) == t[5]
    # the quantile is where the tail is alpha / 2 (scipy's own tail: not its quantile's error)
    tail = sc.stdtr(dof, -t)
    assert _rel(tail[dof < 1e5], alpha / 2) < 1e-12


def test_beta_tails_both_accurate():
    """I_x(a, b) and its complement each accurate where it is the smaller (the far tail of a
    strip with a wrong set)."""
    a, b = 3.5, 445.0
    for x in (1e-4, 0.01, 0.05):
        I, Ic = special.beta_inc(a, b, x)
        assert _rel(I, sc.betainc(a, b, x)) < 1e-13
        assert _rel(Ic, sc.betaincc(a, b, x)) < 1e-12 or sc.betaincc(a, b, x) > 0.5
    I, Ic = special.beta_inc(0.5, 0.5, 1 - 2.5e-12, 2.5e-12)  # the tail given by its own y
    assert _rel(Ic, sc.betainc(0.5, 0.5, 2.5e-12)) < 1e-12
    assert math.isclose(float(I[0] + Ic[0]), 1.0, rel_tol=1e-15)
