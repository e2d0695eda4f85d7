"""Estimation: estimability, weighted least squares and the congruency tests.

Everything works on normal equations N = A^T P A, n = A^T P l of the *base* parameters, so one
Jacobian serves every parameterisation (u_base = T u, N_T = T^T N T) and every method (the direct
fit of discrepancies here, the self-calibrating adjustment elsewhere).

Estimability is judged on the column-scaled normal matrix S = D N_T D, D = diag(N_T)^-1/2: its
eigenvalues are the squared singular values of the column-equilibrated design, and a direction
whose singular value is below ``tol`` times the largest is not determined by the data.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from .parameters import Parameterisation, base_names, candidate_groups


@dataclass(frozen=True)
class Normals:
    """Normal equations of one group of observations, in base parameters."""

    N: np.ndarray  # (K, K) A^T P A
    n: np.ndarray  # (K,) A^T P l
    lPl: float  # l^T P l
    n_obs: int  # number of scalar observations
    # (K, K) the normal matrix with the a priori weights, where N carries estimated variance
    # components: what is estimable is judged on it, so that a variance factor (which may
    # collapse on noise-free data) cannot change the parameter set; None: N itself
    N_rank: np.ndarray | None = None

    @property
    def rank_matrix(self) -> np.ndarray:
        return self.N if self.N_rank is None else self.N_rank

    def __add__(self, other: Normals) -> Normals:
        both = self.N_rank is not None or other.N_rank is not None
        return Normals(self.N + other.N, self.n + other.n, self.lPl + other.lPl,
                       self.n_obs + other.n_obs,
                       self.rank_matrix + other.rank_matrix if both else None)

    def __sub__(self, other: Normals) -> Normals:
        both = self.N_rank is not None or other.N_rank is not None
        return Normals(self.N - other.N, self.n - other.n, self.lPl - other.lPl,
                       self.n_obs - other.n_obs,
                       self.rank_matrix - other.rank_matrix if both else None)


def normals(Aw: np.ndarray, lw: np.ndarray) -> Normals:
    """Normal equations of whitened rows."""
    return Normals(Aw.T @ Aw, Aw.T @ lw, float(lw @ lw), int(lw.size))


def scaled_spectrum(N: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (ascending, clipped at 0) and eigenvectors of diag(s) N diag(s)."""
    ev, vec = np.linalg.eigh(N * scale[:, None] * scale[None, :])
    return np.clip(ev, 0, None), vec


def reference_eigenvalue(N: np.ndarray, f: float) -> float:
    """Largest eigenvalue of the base normal matrix in tangent units.

    Singular values are judged against this one reference, not against the largest of the
    subset in hand: a lone weak parameter must not look well determined because it is alone.
    """
    rows = (N.shape[0] - 5) // 2
    base = Parameterisation.of(base_names(rows), rows)
    return float(scaled_spectrum(N, base.tangent_scale(f))[0][-1])


def relative_singular_values(ev: np.ndarray, top: float | None = None) -> np.ndarray:
    """Singular values of the scaled design relative to ``top`` (default: the largest)."""
    if top is None:
        top = ev[-1] if ev.size else 0.0
    return np.sqrt(ev / top) if top > 0 else np.zeros_like(ev)


def full_rank(N: np.ndarray, param: Parameterisation, f: float, tol: float,
              top: float | None = None) -> bool:
    """True if every named parameter of ``param`` is determined (singular values above tol)."""
    NT = param.T.T @ N @ param.T
    ev, _ = scaled_spectrum(NT, param.tangent_scale(f))
    top = reference_eigenvalue(N, f) if top is None else top
    return bool(relative_singular_values(ev, top)[0] > tol)


def select_auto(N: np.ndarray, rows: int, f: float, tol: float) -> Parameterisation:
    """The largest estimable set of named parameters, built group by group.

    Groups are tried in the order of :func:`postcal.parameters.candidate_groups`; a pair of
    mirrored rows (e.g. pa1, pa3) is taken separately if both are determined, else tied (pa13:
    pa1 = pa3 assumed), else left out.
    """
    names: list[str] = []
    top = reference_eigenvalue(N, f)
    for group in candidate_groups(rows):
        options = [list(group)]
        if len(group) == 2:
            kind = group[0][:2]
            options.append([f"{kind}{group[0][2:]}{group[1][2:]}"])
        for option in options:
            trial = Parameterisation.of(names + option, rows)
            if full_rank(N, trial, f, tol, top):
                names += option
                break
    return Parameterisation.of(names, rows)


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

    @property
    def base_values(self) -> np.ndarray:
        """Base parameter vector u_base = T u (used for corrections)."""
        return self.param.T @ self.values


def solve_normals(neq: Normals, param: Parameterisation, f: float, tol: float) -> Estimate:
    """Solve the normal equations of ``param`` on the subspace the data determine.

    The columns are scaled to tangent units (rad; p/f for p terms) so that the singular values
    compare like with like; directions below ``tol`` times the largest are left undetermined
    (pseudo-inverse), and a parameter with a component along them is not estimable.
    """
    T = param.T
    NT, nT = T.T @ neq.N @ T, T.T @ neq.n
    d = param.tangent_scale(f)
    Nr = neq.rank_matrix
    ev, vec = scaled_spectrum(T.T @ Nr @ T, d)
    sv = relative_singular_values(ev, reference_eigenvalue(Nr, f))
    keep = sv > tol
    V = vec[:, keep]
    if neq.N_rank is None:
        Qs = (V / ev[keep]) @ V.T  # pseudo-inverse of the scaled matrix
    else:  # the inverse of N on the subspace that the a priori normals determine
        M = V.T @ (NT * d[:, None] * d[None, :]) @ V
        Qs = V @ np.linalg.solve(M, V.T) if V.size else np.zeros((d.size, d.size))
    Q = Qs * d[:, None] * d[None, :]
    values = Q @ nT
    # a parameter is estimable if it has no share in the undetermined directions: the norm of
    # its unit vector projected on them (scaled space).  Linearising at the deformed
    # coordinates leaves shares of the order of the parameters (1e-4); a real share is > 0.1.
    share = np.sqrt((vec[:, ~keep] ** 2).sum(axis=1))
    estimable = (share < 0.02) & (np.diag(T.T @ Nr @ T) > 0)
    null = np.where(np.abs(vec[:, ~keep]) < 0.02, 0.0, vec[:, ~keep]) * d[:, None]
    return Estimate(param, values, Q, estimable, int(keep.sum()), null, sv)


def describe_null(null: np.ndarray, names: tuple[str, ...]) -> list[str]:
    """Undetermined combinations in named terms, e.g. ['pd13 - ps13', 'pd2 - ps2'].

    The null space is brought to reduced row-echelon form so that each combination leads with
    its own parameter (a canonical basis, independent of the eigen-solver's rotation).
    """
    M = np.array(null.T, dtype=float)
    M /= np.abs(M).max(axis=1, keepdims=True)
    lead = 0
    for i in range(M.shape[0]):
        while lead < M.shape[1] and np.abs(M[i:, lead]).max() < 1e-2:
            lead += 1
        if lead == M.shape[1]:
            break
        j = i + int(np.argmax(np.abs(M[i:, lead])))
        M[[i, j]] = M[[j, i]]
        M[i] /= M[i, lead]
        others = np.arange(M.shape[0]) != i
        M[others] -= np.outer(M[others, lead], M[i])
        lead += 1
    out = []
    for z in M:
        terms = []
        for coef, name in zip(z, names):
            if abs(coef) < 0.01:
                continue
            sign = "-" if coef < 0 else "+"
            mag = "" if abs(abs(coef) - 1) < 0.005 else f"{abs(coef):.3g} "
            terms.append(f"{sign} {mag}{name}")
        text = " ".join(terms)
        out.append(text[2:] if text.startswith("+ ") else text)
    return out


@dataclass(frozen=True)
class FTest:
    """F test of a hypothesis that removes ``df1`` parameters, against ``df2`` residual dof."""

    F: float | None  # test statistic (None when there is no residual scatter to test against)
    df1: int
    df2: int
    p_value: float | None
    alpha: float
    passed: bool | None  # True: the hypothesis of congruency is kept

    def to_dict(self) -> dict:
        return {"F": self.F, "df1": self.df1, "df2": self.df2, "p_value": self.p_value,
                "alpha": self.alpha, "congruent": self.passed}


def residual_ss(neq: Normals, est: Estimate) -> float:
    """v^T P v = l^T P l - u^T n (normal-equation form; clipped at zero)."""
    return max(neq.lPl - float(est.values @ (est.param.T.T @ neq.n)), 0.0)


def f_test(omega_h: float, omega: float, df1: int, df2: int, alpha: float) -> FTest:
    """F = ((Omega_H - Omega)/df1) / (Omega/df2) for a restricted fit Omega_H of a full fit Omega."""
    if df1 <= 0 or df2 <= 0 or omega <= 0:
        return FTest(None, df1, df2, None, alpha, None)
    F = max(omega_h - omega, 0.0) / df1 / (omega / df2)
    p = float(stats.f.sf(F, df1, df2))
    return FTest(float(F), df1, df2, p, alpha, bool(p >= alpha))


# --- data snooping and reliability ---------------------------------------------------------------

#: non-centrality of Baarda's B method for alpha0 = 0.001 and power 0.80
DELTA0 = 4.13


@dataclass(frozen=True)
class Snooping:
    """Data snooping of grouped observations (3 whitened rows per tie pair)."""

    keep: np.ndarray  # (g,) bool: the group is kept
    rejected: tuple[tuple[int, float, np.ndarray, np.ndarray], ...]  # (group, w, v_w (3,), r (3,)), in order
    threshold: float  # critical |w|
    redundancy: np.ndarray  # (3g,) redundancy numbers r_i = 1 - h_ii at the final solution (0 for rejected)
    sigma0: float | None  # final a posteriori sd of unit weight


def _hat_diagonal(Aw: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """h_ii = a_i Q a_i^T for every whitened row (the redundancy is 1 - h_ii)."""
    return ((Aw @ Q) * Aw).sum(axis=1)


def snoop(Aw: np.ndarray, lw: np.ndarray, param: Parameterisation, f: float, tol: float,
          alpha0: float, keep: np.ndarray | None = None, max_rejections: int | None = None,
          group: int = 3, eligible: np.ndarray | None = None) -> Snooping:
    """Data snooping (Baarda; normalised with the a posteriori sigma0, i.e. Pope's tau variant,
    because the a priori weights of the discrepancies are often only relative).

    One test per group (a tie pair, ``group`` rows) at level ``alpha0``: the largest of its
    normalised residuals |w_i| = |v_i| / (s0 sqrt(r_i)) against the two-sided normal quantile of
    alpha0 / group (Bonferroni), so that a good pair is rejected with probability alpha0.  One
    group is rejected per iteration, the largest |w| first; then the solution is repeated
    without it.  Rows with r_i < 0.05 cannot be tested and are skipped, and so are groups not
    ``eligible`` (already tested in another solution: testing twice doubles the false alarms).
    """
    n_groups = lw.size // group
    keep = np.ones(n_groups, dtype=bool) if keep is None else keep.copy()
    k = float(stats.norm.isf(alpha0 / (2 * group)))
    limit = n_groups if max_rejections is None else max_rejections
    rejected = []
    rows = np.repeat(keep, group)
    neq = normals(Aw[rows], lw[rows])
    while True:
        rows = np.repeat(keep, group)
        est = solve_normals(neq, param, f, tol)
        Qb = param.T @ est.cofactor @ param.T.T
        v = lw - Aw @ est.base_values
        r = np.where(rows, 1.0 - _hat_diagonal(Aw, Qb), 0.0)
        dof = int(rows.sum()) - est.rank
        if dof <= 0:
            return Snooping(keep, tuple(rejected), k, r, None)
        s0 = float(np.sqrt((v[rows] ** 2).sum() / dof))
        testable = rows & (r > 0.05)
        if eligible is not None:
            testable &= np.repeat(eligible, group)
        w = np.zeros_like(v)
        w[testable] = v[testable] / (s0 * np.sqrt(r[testable]))
        worst = int(np.argmax(np.abs(w)))
        if abs(w[worst]) <= k or len(rejected) >= limit or s0 == 0:
            return Snooping(keep, tuple(rejected), k, r, s0)
        g = worst // group
        sl = slice(group * g, group * g + group)
        rejected.append((g, float(abs(w[worst])), v[sl].copy(), r[sl].copy()))
        keep[g] = False
        neq = neq - normals(Aw[sl], lw[sl])  # downdate: the pair leaves the normal equations


def minimal_detectable_blunder(redundancy: np.ndarray, sd: np.ndarray, s0: float) -> np.ndarray:
    """Baarda's internal reliability: MDB = delta0 s0 sd / sqrt(r) (same unit as sd; inf where
    r ~ 0: a blunder there cannot be detected)."""
    with np.errstate(divide="ignore"):
        return np.where(redundancy > 1e-6, DELTA0 * s0 * sd / np.sqrt(np.maximum(redundancy, 1e-300)),
                        np.inf)


def robust_weights(Aw: np.ndarray, lw: np.ndarray, param: Parameterisation, f: float, tol: float,
                   method: str, keep: np.ndarray, group: int = 3, iterations: int = 30,
                   c: float | None = None) -> tuple[np.ndarray, float | None]:
    """Iteratively reweighted least squares; returns weight factors (one per row) and sigma0.

    Standardised residual u = v / (s0 sqrt(r)) with s0 from the median absolute residual
    (1.4826 MAD, not inflated by the outliers).  Huber: w = min(1, c/|u|), c = 1.5; Danish
    (Krarup): w = 1 for |u| <= c, exp(1 - (u/c)^2) beyond, c = 2.5.  Rows of groups not kept
    have weight 0.
    """
    c = c if c is not None else (1.5 if method == "huber" else 2.5)
    base = np.repeat(keep, group).astype(float)
    w = base.copy()
    s0 = None
    for _ in range(iterations):
        sw = np.sqrt(w)
        est = solve_normals(normals(Aw * sw[:, None], lw * sw), param, f, tol)
        Qb = param.T @ est.cofactor @ param.T.T
        v = lw - Aw @ est.base_values
        r = np.clip(1.0 - w * _hat_diagonal(Aw, Qb), 0.05, 1.0)
        live = base > 0
        s0 = float(1.4826 * np.median(np.abs(v[live]))) or 1e-300
        u = np.abs(v) / (s0 * np.sqrt(r))
        if method == "huber":
            new = np.minimum(1.0, c / np.maximum(u, 1e-300))
        else:
            new = np.where(u <= c, 1.0, np.exp(1.0 - (u / c) ** 2))
        new *= base
        if np.abs(new - w).max() < 1e-4:
            return new, s0
        w = new
    return w, s0


def variance_components(Aw: np.ndarray, lw: np.ndarray, param: Parameterisation, f: float,
                        tol: float, group: np.ndarray, n_groups: int,
                        iterations: int = 30) -> np.ndarray:
    """Variance components of observation groups (e.g. planimetric and height discrepancies),
    by iterated estimation: s_g^2 <- s_g^2 (v_g^T v_g / r_g) with r_g the sum of the redundancy
    numbers of the group, until the factors settle (Foerstner's simplification of Helmert's
    estimator).  Returns the sd factors s_g: the a posteriori sd of group g is s_g times its
    a priori sd."""
    s2 = np.ones(n_groups)
    for _ in range(iterations):
        w = 1.0 / np.sqrt(s2[group])
        A, l = Aw * w[:, None], lw * w
        est = solve_normals(normals(A, l), param, f, tol)
        Qb = param.T @ est.cofactor @ param.T.T
        v = l - A @ est.base_values
        r = 1.0 - _hat_diagonal(A, Qb)
        if (v @ v) <= 1e-18 * (l @ l):
            break  # noise-free at rounding level: the residuals say nothing about the ratio
        ratio = np.array([(v[group == g] ** 2).sum() / max(r[group == g].sum(), 1e-12)
                          for g in range(n_groups)])
        new = s2 * ratio
        if not np.isfinite(new).all() or new.max() <= 0:
            break
        # a component at zero would get infinite weight: sd factors more than 10 apart are not
        # data but rounding or linearisation error (noise-free blocks)
        s2 = np.maximum(new, 1e-2 * new.max())
        if np.abs(ratio - 1).max() < 1e-6:
            break
    return np.sqrt(s2)
