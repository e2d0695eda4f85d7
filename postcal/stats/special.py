"""The special functions behind the distributions, in numpy: the normal integral, the
regularised incomplete gamma and beta functions, Student's t quantile.

postcal needs five distribution functions (:mod:`postcal.stats.distributions`); scipy.special
has them, but importing it costs 0.15-0.2 s on every start, more than a direct solve of 10,000
models spends in its tests.  These are the classical algorithms, vectorised over arrays, accurate
to 1e-12 relative where postcal uses them (tests/stats/test_special.py compares them with
scipy.special and with 40-digit values); I_x(a, b) with a of 10^5 and more at x near 1 (the F
tests of blocks of 100,000 models) to 1e-10, 5e-10 at 10^7:

- the normal integral from ``math.erfc`` and its quantile from ``statistics.NormalDist``
  (Wichura's AS 241, 1e-16 relative);
- P(a, x) and Q(a, x) by the power series (x < a + 1) and Legendre's continued fraction
  (x >= a + 1), each giving the smaller tail directly (Numerical Recipes 6.2);
- I_x(a, b) by its continued fraction in the modified Lentz form, on the side of the mean where
  it converges (x < (a + 1) / (a + b + 2); else 1 - I_{1-x}(b, a)) (Numerical Recipes 6.4);
- the prefactors x^a e^-x / Gamma(a) and x^a (1-x)^b / B(a, b) through Stirling's series with
  log1p, so that a million degrees of freedom lose no digits to the cancellation of
  log Gamma terms of 10^7 (the direct form would lose 8 of them);
- Student's t quantile by Newton's iteration on the upper tail from the Cornish-Fisher
  expansion (Abramowitz and Stegun 26.7.5), which is itself exact to 1e-16 beyond 10^4 dof.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

__all__ = ["beta_inc", "gamma_inc", "normal_cdf", "normal_quantile", "t_upper_quantile"]

EPS = 1e-16  # relative convergence of the series and continued fractions
TINY = 1e-300  # the Lentz guard against a zero denominator
MAX_TERMS = 200_000  # enough for 10^9 degrees of freedom (about 9 sqrt(a) terms)
_LN_2PI = math.log(2.0 * math.pi)
_lgamma = np.frompyfunc(math.lgamma, 1, 1)


def normal_cdf(x: float) -> float:
    """Phi(x) = P(N(0, 1) <= x), from erfc on the side where it is accurate."""
    if x < 0:
        return 0.5 * math.erfc(-x / math.sqrt(2.0))
    return 1.0 - 0.5 * math.erfc(x / math.sqrt(2.0))


def normal_quantile(p: float) -> float:
    """Phi^-1(p) for 0 < p < 1."""
    return NormalDist().inv_cdf(p)


def _stirling_delta(z: np.ndarray) -> np.ndarray:
    """delta(z) = ln Gamma(z) - [(z - 1/2) ln z - z + ln(2 pi) / 2], z > 0: the series in 1/z
    from z >= 10 (its terms to 1/z^11 reach 1e-17), ln Gamma below (no cancellation there)."""
    z = np.asarray(z, dtype=float)
    out = np.empty_like(z)
    big = z >= 10.0
    w = 1.0 / z[big]
    w2 = w * w
    out[big] = w * (1 / 12 - w2 * (1 / 360 - w2 * (1 / 1260 - w2 * (1 / 1680 - w2 * (
        1 / 1188 - w2 * 691 / 360360)))))
    small = z[~big]
    out[~big] = _lgamma(small).astype(float) - ((small - 0.5) * np.log(small) - small
                                                + 0.5 * _LN_2PI)
    return out


def _log1pmx(d: np.ndarray) -> np.ndarray:
    """ln(1 + d) - d without the cancellation near 0 (a series below |d| = 0.1)."""
    out: np.ndarray = np.log1p(d) - d
    near = np.abs(d) < 0.1
    if near.any():
        x = d[near]
        term = -x * x / 2.0
        s = term.copy()
        power = x * x
        for k in range(3, 20):  # |d|^k / k < 1e-20 by k = 19
            power = power * -x
            s = s - power / k
        out[near] = s
    return out


def gamma_inc(a: np.ndarray | float, x: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """The regularised incomplete gamma functions P(a, x) and Q(a, x) = 1 - P, a > 0, x >= 0
    (broadcast), each accurate relative to itself where it is the smaller."""
    a, x = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(x, dtype=float))
    a, x = a.ravel(), x.ravel()
    P = np.zeros(a.size)
    pos = x > 0
    # ln(x^a e^-x / Gamma(a)) = a (ln(1 + d) - d) + ln(a / 2 pi) / 2 - delta(a), d = (x - a) / a
    front = np.zeros(a.size)
    ap, xp = a[pos], x[pos]
    d = (xp - ap) / ap
    # far below the mode (x < a / 2) a (ln(x / a) - d) itself: ln(1 + d) would lose x / a
    log_lead = np.where(d > -0.5, _log1pmx(np.maximum(d, -0.5)), np.log(xp / ap) - d)
    front[pos] = np.exp(ap * log_lead + 0.5 * np.log(ap / (2 * math.pi)) - _stirling_delta(ap))
    series = pos & (x < a + 1.0)
    if series.any():  # P = x^a e^-x / Gamma(a + 1) sum_n x^n / ((a + 1) ... (a + n))
        aa, xx = a[series], x[series]
        term = np.ones(aa.size)
        total = np.ones(aa.size)
        live = np.ones(aa.size, dtype=bool)
        n = 0
        while live.any() and n < MAX_TERMS:
            n += 1
            term = term * xx / (aa + n)
            total = total + np.where(live, term, 0.0)
            live &= term > EPS * total
        P[series] = front[series] / aa * total
    frac = pos & ~series
    Q = 1.0 - P
    if frac.any():  # Q = x^a e^-x / Gamma(a) / (x + 1 - a - 1 (1 - a) / (x + 3 - a - ...))
        aa, xx = a[frac], x[frac]
        b = xx + 1.0 - aa
        c = np.full(aa.size, 1.0 / TINY)
        d = 1.0 / b
        h = d.copy()
        live = np.ones(aa.size, dtype=bool)
        i = 0
        while live.any() and i < MAX_TERMS:
            i += 1
            an = -i * (i - aa)
            b = b + 2.0
            d = an * d + b
            d = np.where(np.abs(d) < TINY, TINY, d)
            c = b + an / c
            c = np.where(np.abs(c) < TINY, TINY, c)
            d = 1.0 / d
            step = d * c
            h = np.where(live, h * step, h)
            live &= np.abs(step - 1.0) > EPS
        Q[frac] = front[frac] * h
        P[frac] = 1.0 - Q[frac]
    return P, Q


def beta_inc(a: np.ndarray | float, b: np.ndarray | float, x: np.ndarray | float,
             y: np.ndarray | float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The regularised incomplete beta function I_x(a, b) and its complement
    I_y(b, a) = 1 - I_x(a, b), a, b > 0, 0 <= x <= 1 (broadcast); ``y`` = 1 - x computed by the
    caller where it is small (None: 1 - x).  The one of the two on the side of the continued
    fraction's convergence is computed, accurate relative to itself; the other is 1 minus it."""
    a, b, x = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (a, b, x)))
    a, b, x = a.ravel(), b.ravel(), x.ravel()
    y = 1.0 - x if y is None else np.broadcast_to(np.asarray(y, dtype=float), x.shape).ravel()
    swap = x > (a + 1.0) / (a + b + 2.0)
    aa, bb = np.where(swap, b, a), np.where(swap, a, b)
    xx, yy = np.where(swap, y, x), np.where(swap, x, y)
    out = np.zeros(a.size)
    inner = (xx > 0) & (yy > 0)
    out[yy <= 0] = 1.0
    if inner.any():
        out[inner] = _beta_fraction(aa[inner], bb[inner], xx[inner], yy[inner])
    first = np.where(swap, 1.0 - out, out)
    second = np.where(swap, out, 1.0 - out)
    return first, second


def _beta_fraction(a: np.ndarray, b: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """I_x(a, b) where x < (a + 1) / (a + b + 2), 0 < x < 1, y = 1 - x."""
    c_ = a + b
    # ln(x^a y^b / B(a, b)) = a ln(x c / a) + b ln(y c / b) + ln(a b / (2 pi c)) / 2
    #   + delta(c) - delta(a) - delta(b) (Stirling), with x c / a = 1 + e / a and
    #   y c / b = 1 - e / b: one e = x c - a = b - y c for both, from the smaller of x and y,
    #   so that its rounding cancels between the two terms to first order
    # (away from the mode, where 1 + e / a or 1 - e / b is small, the logarithms of x c / a
    # and y c / b themselves)
    e = np.where(x <= y, x * c_ - a, b - y * c_)
    ea, eb = e / a, -e / b
    log_front = (a * np.where(ea > -0.5, np.log1p(np.maximum(ea, -0.5)), np.log(x * c_ / a))
                 + b * np.where(eb > -0.5, np.log1p(np.maximum(eb, -0.5)), np.log(y * c_ / b))
                 + 0.5 * np.log(a * b / (2 * math.pi * c_))
                 + _stirling_delta(c_) - _stirling_delta(a) - _stirling_delta(b))
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c = np.ones(a.size)
    d = 1.0 - qab * x / qap
    d = np.where(np.abs(d) < TINY, TINY, d)
    d = 1.0 / d
    h = d.copy()
    live = np.ones(a.size, dtype=bool)
    m = 0
    while live.any() and m < MAX_TERMS:
        m += 1
        m2 = 2 * m
        for aa in (m * (b - m) * x / ((qam + m2) * (a + m2)),
                   -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + aa * d
            d = np.where(np.abs(d) < TINY, TINY, d)
            c = 1.0 + aa / c
            c = np.where(np.abs(c) < TINY, TINY, c)
            d = 1.0 / d
            step = d * c
            h = np.where(live, h * step, h)
        live &= np.abs(step - 1.0) > EPS
    out: np.ndarray = np.exp(log_front) * h / a
    return out


def t_upper_quantile(dof: np.ndarray | float, q: float) -> np.ndarray:
    """t with P(T_dof > t) = q (0 < q < 1/2), dof > 0 (an array): Newton's iteration on the
    logarithm of the tail, P(T > t) = I_{dof / (dof + t^2)}(dof / 2, 1/2) / 2, in ln t (nearly
    linear there for any dof), from the Cornish-Fisher start."""
    nu = np.atleast_1d(np.asarray(dof, dtype=float)).ravel()
    z = -normal_quantile(q)
    z2 = z * z
    g = ((z2 + 1) * z / 4, ((5 * z2 + 16) * z2 + 3) * z / 96,
         (((3 * z2 + 19) * z2 + 17) * z2 - 15) * z / 384,
         ((((79 * z2 + 776) * z2 + 1482) * z2 - 1920) * z2 - 945) * z / 92160)
    t: np.ndarray = z + g[0] / nu + g[1] / nu ** 2 + g[2] / nu ** 3 + g[3] / nu ** 4
    refine = nu < 1e4  # beyond, the next term of the expansion is below 1e-16 of t (q >= 5e-7)
    if refine.any():
        t[refine] = _t_newton(nu[refine], np.maximum(t[refine], z), q)
    return t


def _t_newton(nu: np.ndarray, t: np.ndarray, q: float) -> np.ndarray:
    """Newton's iteration on ln P(T > t) - ln q in u = ln t:
    u <- u + (ln tail - ln q) tail / (t pdf(t))."""
    log_norm = (_lgamma((nu + 1) / 2).astype(float) - _lgamma(nu / 2).astype(float)
                - 0.5 * np.log(nu * math.pi))
    log_q = math.log(q)
    live = np.ones(t.size, dtype=bool)
    for _ in range(100):
        i = np.flatnonzero(live)
        if i.size == 0:
            break
        ti, ni = t[i], nu[i]
        s = ni + ti * ti
        _, tail2 = beta_inc(0.5, ni / 2, ti * ti / s, ni / s)
        tail = 0.5 * tail2
        pdf = np.exp(log_norm[i] - (ni + 1) / 2 * np.log1p(ti * ti / ni))
        step = np.clip((np.log(tail) - log_q) * tail / (ti * pdf), -2.0, 2.0)
        t[i] = ti * np.exp(step)
        # quadratic convergence: after a step below 1e-9 the error is below 1e-17; each dof
        # stops on its own (its quantile does not depend on the others of the array)
        live[i[np.abs(step) < 1e-9]] = False
    return t
