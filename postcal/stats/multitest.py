"""Multiple testing: the Sidak per-test level and the adjusted p values of a family of tests
(Holm, Benjamini-Hochberg), as the congruency tests of the strips use them (docs/method.md
section 8, congruency of the strips).
"""

from __future__ import annotations

import numpy as np


def sidak_level(alpha: float, m: int) -> float:
    """Per-test level of m independent tests whose family has level alpha (Sidak):
    1 - (1 - alpha)^(1/m)."""
    return float(-np.expm1(np.log1p(-alpha) / m))


def holm(p: np.ndarray) -> np.ndarray:
    """Holm's step-down adjusted p values (family-wise error rate): with p sorted ascending,
    p~_(i) = max_{j <= i} min(1, (m - j + 1) p_(j)); reject where p~ < alpha."""
    p = np.asarray(p, dtype=float)
    m = p.size
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adj
    return out


def benjamini_hochberg(p: np.ndarray) -> np.ndarray:
    """Benjamini-Hochberg adjusted p values (false discovery rate): with p sorted ascending,
    p~_(i) = min_{j >= i} min(1, m p_(j) / j); reject where p~ < alpha."""
    p = np.asarray(p, dtype=float)
    m = p.size
    order = np.argsort(p, kind="stable")
    scaled = m * p[order] / np.arange(1, m + 1)
    adj = np.minimum(1.0, np.minimum.accumulate(scaled[::-1])[::-1])
    out = np.empty(m)
    out[order] = adj
    return out


MULTIPLE_TESTS = {"holm": holm, "fdr": benjamini_hochberg}
