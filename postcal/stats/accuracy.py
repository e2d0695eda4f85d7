"""A priori accuracy of linear models and the influence of unmodelled terms (docs/method.md section 9).

For a design A (n x u), weights P and unit-weight sd s:

    Q = (A^T P A)^-1,  K_u = s^2 Q,  K_v = s^2 (P^-1 - A Q A^T),  D at a row a = s^2 a Q a^T,

and for unmodelled terms A_p b: the estimate is biased by G b with G = Q A^T P A_p, and the
residuals keep (A_p - A G) b, the share of each unmodelled term that stays visible.
Used by ``postcal predict`` (polynomials, the resection of one photo, a block).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import scipy.linalg as sla

from ..config import ANGLE_UNITS
from ..errors import ComputationError


@dataclass(frozen=True)
class Apriori:
    """A priori precision of a linear model and the leakage of unmodelled terms."""

    Q: np.ndarray  # (u, u) cofactor matrix of the unknowns
    s: float  # sd of unit weight
    G: np.ndarray | None = None  # (u, p) bias of the unknowns per unit of each unmodelled term
    residual_share: np.ndarray | None = None  # (n, p) A_p - A G

    @property
    def K_u(self) -> np.ndarray:
        K: np.ndarray = self.s ** 2 * self.Q
        return K

    @property
    def sd(self) -> np.ndarray:
        sd: np.ndarray = self.s * np.sqrt(np.diag(self.Q))
        return sd

    @property
    def correlation(self) -> np.ndarray:
        d = np.sqrt(np.diag(self.Q))
        out: np.ndarray = self.Q / np.outer(d, d)
        return out

    def dispersion(self, rows: np.ndarray) -> np.ndarray:
        """s^2 a Q a^T for each design row a (the variance of the fitted value there)."""
        rows = np.atleast_2d(rows)
        out: np.ndarray = self.s ** 2 * ((rows @ self.Q) * rows).sum(axis=1)
        return out


def cofactor(A: np.ndarray, P: np.ndarray | None = None) -> np.ndarray:
    """Q = (A^T P A)^-1 by a Cholesky factorisation; P is a weight vector or matrix (None: I)."""
    N = _normal(A, P, A)
    try:
        c = sla.cho_factor(N)
    except np.linalg.LinAlgError:
        raise ComputationError("the design is rank deficient: the unknowns are not all "
                               "determined by these points") from None
    Q: np.ndarray = sla.cho_solve(c, np.eye(N.shape[0]))
    return Q


def _normal(A: np.ndarray, P: np.ndarray | None, B: np.ndarray) -> np.ndarray:
    N: np.ndarray
    if P is None:
        N = A.T @ B
    elif P.ndim == 1:
        N = A.T @ (P[:, None] * B)
    else:
        N = A.T @ P @ B
    return N


def apriori(A: np.ndarray, P: np.ndarray | None = None, s: float = 1.0,
            A_p: np.ndarray | None = None) -> Apriori:
    """Precision of the unknowns of ``A`` and, with ``A_p``, the leakage of unmodelled terms."""
    Q = cofactor(A, P)
    if A_p is None:
        return Apriori(Q, s)
    G = Q @ _normal(A, P, A_p)
    return Apriori(Q, s, G, A_p - A @ G)



# --- power polynomials (the paper's section 2) -----------------------------------------------


def polynomial_terms(degree: int) -> list[tuple[int, int]]:
    """Exponents (k, l) of x^k y^l in the paper's order 1, x, y, x2, xy, y2, x3, x2y, xy2, y3 ..."""
    return [(d - j, j) for d in range(degree + 1) for j in range(d + 1)]


def term_name(k: int, l: int) -> str:
    def part(v: str, e: int) -> str:
        return "" if e == 0 else (v if e == 1 else f"{v}{e}")

    return (part("x", k) + part("y", l)) or "1"


def parse_term(name: str) -> tuple[int, int]:
    """'x2y' -> (2, 1); '1' -> (0, 0).  Raises ValueError for anything else."""
    import re

    m = re.fullmatch(r"(?:x(\d*))?(?:y(\d*))?", name.strip())
    if name.strip() == "1":
        return 0, 0
    if not m or not name.strip():
        raise ValueError(f"not a polynomial term: {name!r} (e.g. x, y2, x2y, xy3)")
    k = 0 if m.group(0).find("x") < 0 else int(m.group(1) or 1)
    l = 0 if m.group(0).find("y") < 0 else int(m.group(2) or 1)
    return k, l


def polynomial_design(x: np.ndarray, y: np.ndarray, terms: list[tuple[int, int]]) -> np.ndarray:
    A: np.ndarray = np.column_stack([x ** k * y ** l for k, l in terms])
    return A


@dataclass(frozen=True)
class PolynomialPrediction:
    terms: list[str]
    Q: np.ndarray  # Q_xi = (A_xi^T A_xi)^-1 in normalised coordinates
    Dv: float  # sum of all elements of Q_xi (dispersion at x = y = c, in units of s^2)
    c: float  # normalisation: the largest |coordinate|
    unmodelled: list[str]
    G: np.ndarray  # (terms, unmodelled) G_u_xi = Q_xi A_xi^T A_p_xi
    residual_share: np.ndarray  # (points, unmodelled) A_p_xi - A_xi G

    def to_dict(self) -> dict[str, Any]:
        return {"terms": self.terms, "Q": self.Q.tolist(), "Dv": self.Dv, "c": self.c,
                "unmodelled": self.unmodelled, "G": self.G.tolist(),
                "G_column_sums": self.G.sum(axis=0).tolist(),
                "residual_share": self.residual_share.tolist()}


def predict_polynomial(x: np.ndarray, y: np.ndarray, degree: int,
                       unmodelled: Sequence[tuple[int, int]] = ()) -> PolynomialPrediction:
    """The paper's polynomial prediction: coordinates normalised by c = max |coordinate|."""
    c = float(max(np.abs(x).max(), np.abs(y).max()))
    if c == 0:
        raise ComputationError("all points are at the origin: nothing to normalise by")
    xi, eta = x / c, y / c
    terms = polynomial_terms(degree)
    if len(x) < len(terms):
        raise ComputationError(f"{len(x)} points cannot determine the {len(terms)} terms of a "
                               f"degree-{degree} polynomial")
    A = polynomial_design(xi, eta, terms)
    Ap = polynomial_design(xi, eta, list(unmodelled)) if unmodelled else np.zeros((len(x), 0))
    pred = apriori(A, None, 1.0, Ap)
    return PolynomialPrediction([term_name(*t) for t in terms], pred.Q, float(pred.Q.sum()), c,
                                [term_name(*t) for t in unmodelled], cast(np.ndarray, pred.G),
                                cast(np.ndarray, pred.residual_share))


def format_polynomial(p: PolynomialPrediction) -> str:
    w = 8
    degree = max(sum(parse_term(t)) for t in p.terms)
    lines = [f"[[Polynomial]] degree {degree}, {len(p.terms)} terms; coordinates normalised by "
             f"c = {p.c:.6g}", "[[Q_xi]] (cofactors of the terms, unit weight 1)",
             " " * 6 + "".join(f"{t:>{w}}" for t in p.terms)]
    for t, row in zip(p.terms, p.Q):
        lines.append(f"{t:<6}" + "".join(f"{v:>{w}.3f}" for v in row))
    lines.append(f"D_v = sum of Q_xi = {p.Dv:.4f} s^2 (dispersion of the residual deviation at "
                 "x = y = c)")
    if p.unmodelled:
        lines += ["", "[[G_u_xi]] (share of each unmodelled term absorbed by each term)",
                  " " * 6 + "".join(f"{t:>{w}}" for t in p.unmodelled)]
        for t, row in zip(p.terms, p.G):
            lines.append(f"{t:<6}" + "".join(f"{v:>{w}.3f}" for v in row))
        lines.append(f"{'sum':<6}" + "".join(f"{v:>{w}.3f}" for v in p.G.sum(axis=0)))
        rms = np.sqrt((p.residual_share ** 2).mean(axis=0))
        lines.append(f"{'rms v':<6}" + "".join(f"{v:>{w}.3f}" for v in rms)
                     + "   (residual share A_p - A G at the points, RMS)")
    return "\n".join(lines)


# --- resection of one vertical photo (the paper's (13)-(15)) ---------------------------------


def format_resection(K: np.ndarray, n_points: int, f: float, H: float, sd_image: float,
                     closed_difference: float | None, angle_unit: str = "mgon") -> str:
    """The printed result of ``postcal predict resection``: sd in mm and the display unit and
    the correlation matrix (dimensionless; |r| < 1e-9 is written 0).  The covariance itself, in
    mixed SI units (m, rad), is in the JSON output.

    Parameters
    ----------
    K : ndarray (6, 6)
        Covariance of Xs, Ys, Zs (m), phi, omega, kappa (rad).
    n_points : int
    f, H, sd_image : float
        Camera constant (mm), flying height (m), sd of an image coordinate (mm).
    closed_difference : float or None
        Largest relative difference of the closed form (13)-(15); None: not applicable.
    angle_unit : str
        Display unit of the angles.

    Returns
    -------
    str
    """
    k = ANGLE_UNITS[angle_unit]
    sd = np.sqrt(np.diag(K))
    shown = [(1000 * v, "mm") if i < 3 else (k * v, angle_unit) for i, v in enumerate(sd)]
    lines = [f"[[Resection]] {n_points} points, f = {f:g} mm, H = {H:g} m, image sd "
             f"{sd_image * 1000:.1f} um", "  a priori sd:"]
    lines.append("    " + ", ".join(f"{n} {v:.3g} {u}" for n, (v, u) in zip(EO_NAMES[:3], shown[:3])))
    lines.append("    " + ", ".join(f"{n} {v:.3g} {u}" for n, (v, u) in zip(EO_NAMES[3:], shown[3:])))
    C = K / np.outer(sd, sd)
    C[np.abs(C) < 1e-9] = 0.0
    lines.append("  correlations (dimensionless; the covariance in m and rad: --json):")
    lines.append(f"  {'':<7}" + "".join(f"{n:>8}" for n in EO_NAMES))
    for n, row in zip(EO_NAMES, C):
        lines.append(f"  {n:<7}" + "".join(f"{v + 0.0:>8.3f}" for v in row))
    if closed_difference is not None:
        agree = closed_difference < 1e-9
        lines.append(f"  closed form (13)-(15): {'agrees' if agree else 'DISAGREES'} with the "
                     f"numerical inverse (largest relative difference {closed_difference:.2g})")
    else:
        lines.append("  closed form (13)-(15): not applicable (the layout is not symmetric about "
                     "both axes)")
    return "\n".join(lines)


EO_NAMES = ("Xs", "Ys", "Zs", "phi", "omega", "kappa")


def resection_design(x: np.ndarray, y: np.ndarray, f: float, H: float) -> np.ndarray:
    """Design (2n, 6) of the image coordinates of a vertical photo at height H (m) above flat
    ground, unknowns Xs, Ys, Zs (m), phi, omega, kappa (rad), image coordinates in mm.

    With m = -x/f, n = -y/f and the rotation signs of docs/method.md section 1 (a rotation of the
    bundle moves its rays by eq. (3); the image point of a fixed ground point moves the other way):
    dx = -f [dXs/H - m dZs/H + (1+m^2) dphi + m n domega - n dkappa],
    dy = -f [dYs/H - n dZs/H + m n dphi + (1+n^2) domega + m dkappa].
    """
    m, n = -x / f, -y / f
    one, zero = np.ones_like(x), np.zeros_like(x)
    ax = -f * np.column_stack([one / H, zero, -m / H, 1 + m * m, m * n, -n])
    ay = -f * np.column_stack([zero, one / H, -n / H, m * n, 1 + n * n, m])
    return np.vstack([ax, ay])


def resection_closed_form(x: np.ndarray, y: np.ndarray, f: float, H: float) -> np.ndarray:
    """Cofactor matrix (6 x 6) of the resection for a layout symmetric about both axes, from
    the paper's (13)-(15): with xi = x/c, eta = y/c, c = max |coordinate| (image, mm),

    r = (f^4/c^4) n + (2 f^2/c^2) sum xi^2 + sum xi^4 + sum xi^2 eta^2,
    t = (f^2/c^2) n + sum xi^2,  D = n r - t^2,
    Q(Xs) = (H^2/f^2) r/D, Q(Xs, phi) = -(H/c^2) t/D (as docs/method.md section 9; (Ys, omega) alike),
    Q(phi) = (f^2/c^4) n/D,
    Q(Zs) = (H^2/c^2)/sum(xi^2 + eta^2), Q(kappa) = (1/c^2)/sum(xi^2 + eta^2),

    and the same for (Ys, omega) with xi and eta exchanged.  Unit weight: an image coordinate
    of sd 1 mm; Q(Xs) in m^2 per mm^2, Q(phi) in rad^2 per mm^2.
    """
    c = float(max(np.abs(x).max(), np.abs(y).max()))
    xi, eta = x / c, y / c
    n = float(x.size)
    Q = np.zeros((6, 6))
    for (pos, ang), a, b in (((0, 3), xi, eta), ((1, 4), eta, xi)):
        r = (f ** 4 / c ** 4) * n + (2 * f ** 2 / c ** 2) * (a * a).sum() + (a ** 4).sum() + (a * a * b * b).sum()
        t = (f ** 2 / c ** 2) * n + (a * a).sum()
        D = n * r - t * t
        Q[pos, pos] = (H ** 2 / f ** 2) * r / D
        Q[ang, ang] = (f ** 2 / c ** 4) * n / D
        Q[pos, ang] = Q[ang, pos] = -(H / c ** 2) * t / D
    s2 = (xi * xi + eta * eta).sum()
    Q[2, 2] = (H ** 2 / c ** 2) / s2
    Q[5, 5] = (1 / c ** 2) / s2
    return Q


def is_symmetric_layout(x: np.ndarray, y: np.ndarray, tol: float = 1e-6) -> bool:
    """True if the points are symmetric about both image axes (the closed form's assumption)."""
    pts = {(round(a / tol), round(b / tol)) for a, b in zip(x, y)}
    return all(((round(-a / tol), round(b / tol)) in pts) and ((round(a / tol), round(-b / tol)) in pts)
               for a, b in zip(x, y))
