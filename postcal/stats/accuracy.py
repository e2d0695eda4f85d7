"""A priori accuracy of linear models and the influence of unmodelled terms (docs/method.md section 9).

For a design A (n x u), weights P and unit-weight sd s:

    Q = (A^T P A)^-1,  K_u = s^2 Q,  K_v = s^2 (P^-1 - A Q A^T),  D at a row a = s^2 a Q a^T,

and for unmodelled terms A_p b: the estimate is biased by G b with G = Q A^T P A_p, and the
residuals keep (A_p - A G) b, the share of each unmodelled term that stays visible.
Used by ``postcal predict`` (polynomials, the resection of one photo, a block).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, cast

import numpy as np
import scipy.linalg as sla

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


RANK_TOLERANCE = 1e-12  # smallest / largest eigenvalue of the scaled normals: rank deficient


def cofactor(A: np.ndarray, P: np.ndarray | None = None) -> np.ndarray:
    """Q = (A^T P A)^-1 by a Cholesky factorisation; P is a weight vector or matrix (None: I)."""
    N = _normal(A, P, A)
    # judged on the diagonally scaled matrix (unknowns of different units): a Cholesky succeeds
    # in rounding on points on a line, with sd of 1e9
    d = np.sqrt(np.clip(np.diag(N), 0.0, None))
    ev = np.linalg.eigvalsh(N / np.outer(np.where(d > 0, d, 1.0), np.where(d > 0, d, 1.0)))
    try:
        if (d == 0).any() or ev[0] <= RANK_TOLERANCE * ev[-1]:
            raise np.linalg.LinAlgError
        c = sla.cho_factor(N)
    except np.linalg.LinAlgError:
        raise ComputationError("the design is rank deficient: the unknowns are not all "
                               "determined by these points (on a line, or too few)") from None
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


Point = tuple[float, float, bool]  # (u, v, normalised): --at XI,ETA (True) or X,Y in the points' unit


@dataclass(frozen=True)
class PolynomialAt:
    """Formula (26) at one point (xi, eta): what each fitted term absorbs of each unmodelled one.

    ``G[j, h] = G_u_xi[j, h] xi^k_j eta^l_j``: the part of term j in the fit of the unmodelled
    term h, per unit d_h (the value of term h at x = y = c); ``absorbed`` is its sum over j,
    ``residual`` = xi^k_h eta^l_h - absorbed, what remains of term h there.  ``D`` = a Q_xi a^T
    with a the design row at the point: the dispersion of the fitted polynomial there (s = 1).
    """

    xi: float
    eta: float
    D: float
    G: np.ndarray  # (terms, unmodelled)
    absorbed: np.ndarray  # (unmodelled,)
    residual: np.ndarray  # (unmodelled,)


@dataclass(frozen=True)
class PolynomialPrediction:
    """The paper's section 2 for one point scheme: Q_xi (9), D_v (12), K_V (11), G_u_xi (25)."""

    terms: list[str]
    Q: np.ndarray  # Q_xi = (A_xi^T A_xi)^-1 in normalised coordinates
    Dv: float  # sum of all elements of Q_xi (dispersion at x = y = c, in units of s^2)
    c: float  # normalisation: the largest |coordinate|
    unmodelled: list[str]
    G: np.ndarray  # (terms, unmodelled) G_u_xi = Q_xi A_xi^T A_p_xi
    residual_share: np.ndarray  # (points, unmodelled) A_p_xi - A_xi G
    xi: np.ndarray  # (points,) x / c
    eta: np.ndarray  # (points,) y / c
    ids: tuple[str, ...] = ()  # point ids, for the K_V table
    at: tuple[PolynomialAt, ...] = ()  # formula (26) at the points asked for

    @property
    def K_V(self) -> np.ndarray:
        """(11) with s = 1: A_xi Q_xi A_xi^T (points x points), the covariance of the fitted
        polynomial at the points (the paper's "residual deviations" V_1 = A dU_1)."""
        A = polynomial_design(self.xi, self.eta, [parse_term(t) for t in self.terms])
        K: np.ndarray = A @ self.Q @ A.T
        return K

    def to_dict(self) -> dict[str, Any]:
        return {"terms": self.terms, "Q": self.Q.tolist(), "Dv": self.Dv, "c": self.c,
                "unmodelled": self.unmodelled, "G": self.G.tolist(),
                "G_column_sums": self.G.sum(axis=0).tolist(),
                "residual_share": self.residual_share.tolist(),
                "points": {"id": list(self.ids), "xi": self.xi.tolist(), "eta": self.eta.tolist()},
                "K_V": self.K_V.tolist(),
                "at": [{"xi": a.xi, "eta": a.eta, "x": a.xi * self.c, "y": a.eta * self.c,
                        "D": a.D, "G": named(a.G, self.terms, self.unmodelled),
                        "absorbed": dict(zip(self.unmodelled, a.absorbed.tolist())),
                        "residual": dict(zip(self.unmodelled, a.residual.tolist()))}
                       for a in self.at]}


def named(M: np.ndarray, rows: Sequence[str], cols: Sequence[str]) -> dict[str, dict[str, float]]:
    """A matrix as {row: {column: value}}, for the JSON documents."""
    return {r: dict(zip(cols, v)) for r, v in zip(rows, M.tolist())}


def normalised_point(point: Point, c: float) -> tuple[float, float]:
    """(xi, eta) of an ``--at`` point: as given when normalised, else divided by c."""
    u, v, normalised = point
    return (u, v) if normalised else (u / c, v / c)


def polynomial_at(p: PolynomialPrediction, xi: float, eta: float) -> PolynomialAt:
    """Formula (26), G_(jh)i = G_(jh) xi^k_j eta^l_j, at one normalised point."""
    def row(names: Sequence[str]) -> np.ndarray:
        exps = [parse_term(t) for t in names]
        r: np.ndarray = polynomial_design(np.array([xi]), np.array([eta]), exps)[0] if exps \
            else np.zeros(0)
        return r

    a = row(p.terms)
    G = p.G * a[:, None]
    absorbed = G.sum(axis=0)
    return PolynomialAt(xi, eta, float(a @ p.Q @ a), G, absorbed, row(p.unmodelled) - absorbed)


def predict_polynomial(x: np.ndarray, y: np.ndarray, degree: int,
                       unmodelled: Sequence[tuple[int, int]] = (), ids: Sequence[str] = (),
                       at: Sequence[Point] = ()) -> PolynomialPrediction:
    """The paper's polynomial prediction: coordinates normalised by c = max |coordinate|;
    formula (26) at each point of ``at``."""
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
    out = PolynomialPrediction([term_name(*t) for t in terms], pred.Q, float(pred.Q.sum()), c,
                               [term_name(*t) for t in unmodelled], cast(np.ndarray, pred.G),
                               cast(np.ndarray, pred.residual_share), xi, eta,
                               tuple(str(i) for i in ids))
    return replace(out, at=tuple(polynomial_at(out, *normalised_point(pt, c)) for pt in at))


# --- resection of one vertical photo (the paper's (13)-(15)) ---------------------------------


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


# --- the resection normalised: Q_xi (14), the leakage G_xi (25), (26) (docs/method.md 11) ------


def image_scale(x: np.ndarray, y: np.ndarray) -> float:
    """c = the largest |image coordinate| (mm), the paper's normalisation (10)."""
    c = float(max(np.abs(x).max(), np.abs(y).max()))
    if c == 0:
        raise ComputationError("all points are at the principal point: nothing to normalise by")
    return c


def resection_scales(f: float, H: float, c: float) -> np.ndarray:
    """The factors L of (13) (the square roots of its lambda): H/f, H/f, H/c (m per mm) for Xs,
    Ys, Zs and f/c^2, f/c^2, 1/c (rad per mm) for phi, omega, kappa, so that
    K_u = s^2 diag(L) Q_xi diag(L)."""
    return np.array([H / f, H / f, H / c, f / c ** 2, f / c ** 2, 1 / c])


def normalised_resection_design(x: np.ndarray, y: np.ndarray, f: float, H: float,
                                c: float) -> np.ndarray:
    """A_xi = -A diag(L) (2n x 6, dimensionless): per point and element, the image
    correction in units of c.  dx rows: 1, 0, xi, f^2/c^2 + xi^2, xi eta, eta; dy rows: 0, 1,
    eta, xi eta, f^2/c^2 + eta^2, -xi (xi = x/c, eta = y/c).  The sign makes the constant error
    +1 in Xs, as the paper prints it (docs/method.md section 11)."""
    A: np.ndarray = -resection_design(x, y, f, H) * resection_scales(f, H, c)
    return A


def normalised_resection_cofactor(Q: np.ndarray, f: float, H: float, c: float) -> np.ndarray:
    """Q_xi of (14): Q / (L_i L_j); dimensionless (unit weight: an image
    coordinate of sd 1 mm for Q)."""
    s = resection_scales(f, H, c)
    Qx: np.ndarray = Q / np.outer(s, s)
    return Qx


@dataclass(frozen=True)
class ResectionLeakage:
    """G_xi_x and G_xi_y (25): the normalised orientation absorbed from each unmodelled image
    error d_h x^k y^l / c^(k+l) in x, respectively in y (d_h = b_h c^(k+l), the error at
    x = y = c).  Rows :data:`EO_NAMES`, columns ``terms``."""

    terms: list[str]
    c: float  # mm
    f: float  # mm
    H: float  # m
    G_x: np.ndarray  # (6, terms), errors in x
    G_y: np.ndarray  # (6, terms), errors in y

    def at(self, xi: float, eta: float) -> dict[str, dict[str, np.ndarray]]:
        """(26) for the resection at one normalised point: for errors in x and in y
        (``"x"``, ``"y"``), the image displacement (dx, dy) each element absorbs there,
        G_xi[j, h] A_xi[point, j], per unit d_h.  Summed over the elements it is the fitted
        part of the error; at x = y = c the x part of a shift, a scale or a rotation is 1 or
        1/2 whatever the sign convention."""
        rows = normalised_resection_design(np.array([xi * self.c]), np.array([eta * self.c]),
                                           self.f, self.H, self.c)  # (2, 6): dx, dy
        return {axis: {coord: G * rows[i][:, None] for i, coord in enumerate(("dx", "dy"))}
                for axis, G in (("x", self.G_x), ("y", self.G_y))}


def resection_leakage(x: np.ndarray, y: np.ndarray, f: float, H: float,
                      terms: Sequence[tuple[int, int]]) -> ResectionLeakage:
    """G_xi = Q_xi A_xi^T A_p_xi (25) of a vertical photo, A_p_xi the unmodelled terms
    xi^k eta^l in the x (respectively y) rows and zero in the other."""
    c = image_scale(x, y)
    A = normalised_resection_design(x, y, f, H, c)
    Qx = cofactor(A)
    n = x.size
    P = polynomial_design(x / c, y / c, list(terms)) if terms else np.zeros((n, 0))
    zero = np.zeros_like(P)
    Gx: np.ndarray = Qx @ (A.T @ np.vstack([P, zero]))
    Gy: np.ndarray = Qx @ (A.T @ np.vstack([zero, P]))
    for G in (Gx, Gy):
        G[np.abs(G) < 1e-12] = 0.0  # the zeros of a symmetric layout, without rounding noise
    return ResectionLeakage([term_name(*t) for t in terms], c, f, H, Gx, Gy)
