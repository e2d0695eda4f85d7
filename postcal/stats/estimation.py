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
from typing import Any

import numpy as np

# scipy.special, not scipy.stats: the distribution functions are all we need, and importing
# scipy.stats costs 0.7 s on every start of the CLI
from scipy.special import chdtr, chdtrc, fdtrc, ndtr, ndtri, stdtrit

from ..core.parameters import FloatArray, Parameterisation, base_names, candidate_groups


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

    Groups are tried in the order of :func:`postcal.core.parameters.candidate_groups`; a pair of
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
        u: FloatArray = self.param.T @ self.values
        return u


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
    # p value adjusted for multiplicity (one test of a family, e.g. each strip against the rest);
    # ``passed`` then compares it, not ``p_value``, with ``alpha``
    p_adjusted: float | None = None

    def to_dict(self) -> dict[str, Any]:
        out = {"F": self.F, "df1": self.df1, "df2": self.df2, "p_value": self.p_value,
               "alpha": self.alpha, "congruent": self.passed}
        if self.p_adjusted is not None:
            out["p_adjusted"] = self.p_adjusted
        return out


def residual_ss(neq: Normals, est: Estimate) -> float:
    """v^T P v = l^T P l - u^T n (normal-equation form; clipped at zero)."""
    return max(neq.lPl - float(est.values @ (est.param.T.T @ neq.n)), 0.0)


@dataclass(frozen=True)
class StackedNormals:
    """Normal equations of S groups (e.g. strips) in one parameterisation, stacked for batched
    solves: what :class:`Normals` holds, with a leading axis of length S."""

    N: np.ndarray  # (S, k, k) T^T N_s T
    n: np.ndarray  # (S, k) T^T n_s
    lPl: np.ndarray  # (S,)
    n_obs: np.ndarray  # (S,)

    @classmethod
    def of(cls, groups: list[Normals], param: Parameterisation) -> StackedNormals:
        T = param.T
        N = np.stack([T.T @ g.N @ T for g in groups])
        n = np.stack([T.T @ g.n for g in groups])
        return cls(N, n, np.array([g.lPl for g in groups], dtype=float),
                   np.array([g.n_obs for g in groups], dtype=int))

    def take(self, which: np.ndarray) -> StackedNormals:
        """The groups ``which`` (index or mask)."""
        return StackedNormals(self.N[which], self.n[which], self.lPl[which], self.n_obs[which])

    def total(self) -> StackedNormals:
        """The sum over the groups, as a stack of one."""
        return StackedNormals(self.N.sum(0)[None], self.n.sum(0)[None], self.lPl.sum(keepdims=True),
                              self.n_obs.sum(keepdims=True))

    def minus(self, total: StackedNormals) -> StackedNormals:
        """For every group the total of the others: total - group (normal equations add)."""
        return StackedNormals(total.N - self.N, total.n - self.n, total.lPl - self.lPl,
                              total.n_obs - self.n_obs)

    def residual_ss(self) -> np.ndarray:
        """Omega_s = l^T P l - n^T N^-1 n of every group, by one batched solve (the groups must
        determine all k parameters; clipped at zero)."""
        if self.N.shape[1] == 0:
            omega: FloatArray = np.maximum(self.lPl, 0.0)
            return omega
        x = np.linalg.solve(self.N, self.n[..., None])[..., 0]
        clipped: FloatArray = np.maximum(self.lPl - (x * self.n).sum(axis=1), 0.0)
        return clipped


def stacked_rank(groups: list[Normals], param: Parameterisation, f: float, tol: float) -> np.ndarray:
    """Number of determined directions of ``param`` in each group, judged as
    :func:`solve_normals` does (relative singular values of the column-scaled a priori normals
    against the group's own reference eigenvalue), by batched eigenvalue problems."""
    Nr = np.stack([g.rank_matrix for g in groups])
    rows = (Nr.shape[1] - 5) // 2
    b = Parameterisation.of(base_names(rows), rows).tangent_scale(f)
    top = np.linalg.eigvalsh(Nr * b[:, None] * b[None, :])[:, -1]
    T, d = param.T, param.tangent_scale(f)
    NT = T.T @ Nr @ T  # (S, k, k)
    ev = np.clip(np.linalg.eigvalsh(NT * d[:, None] * d[None, :]), 0, None)
    sv = np.sqrt(ev / np.where(top > 0, top, np.inf)[:, None])
    ranks: np.ndarray = (sv > tol).sum(axis=1)
    return ranks


# --- the same over a stack of groups (e.g. all strips at once) ----------------------------------

def stacked_reference_eigenvalue(N: np.ndarray, f: float) -> np.ndarray:
    """:func:`reference_eigenvalue` of every matrix of a stack (S, K, K) of base normal
    matrices, by one batched eigenvalue problem."""
    rows = (N.shape[1] - 5) // 2
    b = Parameterisation.of(base_names(rows), rows).tangent_scale(f)
    top: FloatArray = np.linalg.eigvalsh(N * b[:, None] * b[None, :])[:, -1]
    return top


def stacked_full_rank(N: np.ndarray, param: Parameterisation, f: float, tol: float,
                      top: np.ndarray) -> np.ndarray:
    """:func:`full_rank` of every matrix of a stack (S, K, K) at once (``top``: their
    reference eigenvalues); bool (S,)."""
    T, d = param.T, param.tangent_scale(f)
    NT = T.T @ N @ T
    ev = np.clip(np.linalg.eigvalsh(NT * d[:, None] * d[None, :]), 0, None)
    with np.errstate(invalid="ignore", divide="ignore"):
        sv = np.where(top[:, None] > 0, np.sqrt(ev / np.where(top > 0, top, 1.0)[:, None]), 0.0)
    ok: np.ndarray = sv[:, 0] > tol if ev.shape[1] else np.ones(N.shape[0], dtype=bool)
    return ok


def stacked_select_auto(N: np.ndarray, rows: int, f: float, tol: float) -> list[Parameterisation]:
    """:func:`select_auto` of every matrix of a stack (S, K, K): the same choice group by
    group, each trial solved for all the matrices that share the names chosen so far (as a
    rule all of them) by one batched eigenvalue problem."""
    S = N.shape[0]
    names: list[tuple[str, ...]] = [()] * S
    top = stacked_reference_eigenvalue(N, f)
    for group in candidate_groups(rows):
        options = [tuple(group)]
        if len(group) == 2:
            kind = group[0][:2]
            options.append((f"{kind}{group[0][2:]}{group[1][2:]}",))
        open_ = np.ones(S, dtype=bool)  # not yet decided for this group
        for option in options:
            for current in dict.fromkeys(names[i] for i in np.flatnonzero(open_)):
                who = np.flatnonzero(open_ & np.array([n == current for n in names]))
                trial = Parameterisation.of(current + option, rows)
                ok = stacked_full_rank(N[who], trial, f, tol, top[who])
                for i in who[ok]:
                    names[i] = current + option
                open_[who[ok]] = False
    return [Parameterisation.of(n, rows) for n in names]


@dataclass(frozen=True)
class StackedEstimate:
    """:func:`solve_normals` of a stack of S normal equations in one parameterisation: what
    :class:`Estimate` holds, with a leading axis of length S."""

    param: Parameterisation
    values: np.ndarray  # (S, k)
    cofactor: np.ndarray  # (S, k, k)
    estimable: np.ndarray  # (S, k) bool
    rank: np.ndarray  # (S,) int
    vectors: np.ndarray  # (S, k, k) eigenvectors of the scaled rank matrix (ascending)
    kept: np.ndarray  # (S, k) bool: the eigenvector is a determined direction
    singular_values: np.ndarray  # (S, k) relative singular values, ascending
    scale: np.ndarray  # (k,) the tangent scale of the parameters

    @property
    def base_values(self) -> np.ndarray:
        """(S, K) base parameter vectors T u."""
        out: FloatArray = self.values @ self.param.T.T
        return out

    @property
    def base_cofactor(self) -> np.ndarray:
        """(S, K, K) T Q T^T."""
        T = self.param.T
        out: FloatArray = T @ self.cofactor @ T.T
        return out

    def base_root(self) -> np.ndarray:
        """(S, K, k) R with R R^T = T Q T^T, from the eigen-decomposition of the cofactor
        in tangent units (well scaled: in base units the p terms are 1e5 times the angles)."""
        d = self.scale
        lam, U = np.linalg.eigh(self.cofactor / (d[:, None] * d[None, :]))
        root: FloatArray = self.param.T @ (d[:, None] * U * np.sqrt(np.clip(lam, 0, None))[:, None, :])
        return root

    def estimate(self, i: int) -> Estimate:
        """Group ``i`` as the :class:`Estimate` :func:`solve_normals` returns."""
        free = self.vectors[i][:, ~self.kept[i]]
        null = np.where(np.abs(free) < 0.02, 0.0, free) * self.scale[:, None]
        return Estimate(self.param, self.values[i], self.cofactor[i], self.estimable[i],
                        int(self.rank[i]), null, self.singular_values[i])


def stacked_solve_normals(N: np.ndarray, n: np.ndarray, param: Parameterisation, f: float,
                          tol: float, N_rank: np.ndarray | None = None) -> StackedEstimate:
    """:func:`solve_normals` of a stack of base normal equations N (S, K, K), n (S, K) (with
    ``N_rank`` (S, K, K): the a priori normal matrices that decide what is determined, as
    :attr:`Normals.N_rank`), all groups in one parameterisation, by batched eigenvalue
    problems and solves.  The same numbers as one :func:`solve_normals` per group (rounding
    aside)."""
    T = param.T
    k = T.shape[1]
    d = param.tangent_scale(f)
    NT, nT = T.T @ N @ T, n @ T
    Nr = N if N_rank is None else N_rank
    ev, vec = np.linalg.eigh((T.T @ Nr @ T) * d[:, None] * d[None, :])
    ev = np.clip(ev, 0, None)
    top = stacked_reference_eigenvalue(Nr, f)
    with np.errstate(invalid="ignore", divide="ignore"):
        sv = np.where(top[:, None] > 0, np.sqrt(ev / np.where(top > 0, top, 1.0)[:, None]), 0.0)
    keep = sv > tol
    V = vec * keep[:, None, :]  # the undetermined directions zeroed
    if N_rank is None:
        inv = np.where(keep, 1.0 / np.where(keep, ev, 1.0), 0.0)
        Qs = (V * inv[:, None, :]) @ V.transpose(0, 2, 1)
    else:  # the inverse of N on the subspace that the a priori normals determine
        M = V.transpose(0, 2, 1) @ (NT * d[:, None] * d[None, :]) @ V
        M = M + np.eye(k)[None] * ~keep[:, :, None]  # identity on the zeroed directions
        Qs = V @ np.linalg.solve(M, V.transpose(0, 2, 1))
    Q = Qs * d[:, None] * d[None, :]
    values = (Q @ nT[..., None])[..., 0]
    share = np.sqrt(((vec * ~keep[:, None, :]) ** 2).sum(axis=2))
    estimable = (share < 0.02) & (np.diagonal(T.T @ Nr @ T, axis1=1, axis2=2) > 0)
    return StackedEstimate(param, values, Q, estimable, keep.sum(axis=1), vec, keep, sv, d)


def stacked_components(Nc: np.ndarray, nc: np.ndarray, lc: np.ndarray, count: np.ndarray,
                       param: Parameterisation, f: float, tol: float,
                       start: np.ndarray | None = None, iterations: int = 30,
                       rtol: float = 1e-5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`estimate_components` of S groups at once, from each group's normal equations
    split by component: Nc (S, C, K, K), nc (S, C, K), lc (S, C) (a priori whitened rows of
    component c) and ``count`` (S, C) rows per component.

    With the rows of component c weighted by 1/s_c^2 the solution x, its base cofactor Q_b and
    per component v_c^T v_c = (l_c - 2 x^T n_c + x^T N_c x) / s_c^2 and the partial
    redundancy r_c = count_c - tr(Q_b N_c) / s_c^2 follow from these sums alone (O(K^2) per
    group, no pass over the rows); the iteration s_c^2 <- s_c^2 v_c^T v_c / r_c is the same,
    each group stopping when its ratios are 1 within ``rtol``.

    Returns the factors s^2 (S, C), the partial redundancies (S, C) of the last iteration and a
    mask (S,) of the groups whose residuals are at the rounding level of these sums (a
    noise-free group: there :func:`estimate_components` must decide on the rows).
    """
    S, C = lc.shape
    s2 = np.ones((S, C)) if start is None else np.array(start, dtype=float, copy=True)
    red = np.zeros((S, C))
    active = np.ones(S, dtype=bool)
    flat = np.zeros(S, dtype=bool)
    for _ in range(iterations):
        a = np.flatnonzero(active)
        if a.size == 0:
            break
        w = 1.0 / s2[a]  # (a, C)
        N = (Nc[a] * w[:, :, None, None]).sum(axis=1)
        n = (nc[a] * w[:, :, None]).sum(axis=1)
        est = stacked_solve_normals(N, n, param, f, tol)
        x, Qb = est.base_values, est.base_cofactor
        xNx = np.einsum("ak,acki,ai->ac", x, Nc[a], x)
        vv = (lc[a] - 2.0 * np.einsum("ak,ack->ac", x, nc[a]) + xNx) * w
        red[a] = count[a] - np.einsum("aki,acik->ac", Qb, Nc[a]) * w
        ll = (lc[a] * w).sum(axis=1)
        # residuals at the rounding level of l^T P l: not resolved by the normal equations
        low = vv.sum(axis=1) <= 1e-11 * ll
        flat[a[low]] = True
        active[a[low]] = False
        live = red[a] > 1e-9
        ratio = np.where(live, vv / np.where(live, red[a], 1.0), 1.0)
        new = s2[a] * ratio
        bad = ~np.isfinite(new).all(axis=1) | (new.max(axis=1) <= 0) | low
        upd = ~bad
        new_ok = new[upd]
        s2[a[upd]] = np.maximum(new_ok, 1e-2 * new_ok.max(axis=1, keepdims=True))
        active[a[bad]] = False
        done = upd & (np.abs(ratio - 1).max(axis=1) < rtol)
        active[a[done]] = False
    return s2, red, flat


def f_sf(F: np.ndarray, df1: np.ndarray | float, df2: np.ndarray | float) -> np.ndarray:
    """P(F(df1, df2) > F), vectorised."""
    p: np.ndarray = fdtrc(df1, df2, F)  # scipy.special has no stubs
    return p


def f_test(omega_h: float, omega: float, df1: int, df2: int, alpha: float) -> FTest:
    """F = ((Omega_H - Omega)/df1) / (Omega/df2) for a restricted fit Omega_H of a full fit Omega."""
    if df1 <= 0 or df2 <= 0 or omega <= 0:
        return FTest(None, df1, df2, None, alpha, None)
    F = max(omega_h - omega, 0.0) / df1 / (omega / df2)
    p = float(fdtrc(df1, df2, F))  # P(F(df1, df2) > F)
    return FTest(float(F), df1, df2, p, alpha, bool(p >= alpha))


# --- distributions and critical values (scipy.special) -------------------------------------------

def normal_critical(alpha: float) -> float:
    """Two-sided critical value of the standard normal: z with P(|N(0,1)| > z) = alpha."""
    return float(-ndtri(alpha / 2))


def t_critical(alpha: float, dof: int | float) -> float:
    """Two-sided critical value of Student's t: t with P(|t_dof| > t) = alpha."""
    return float(stdtrit(dof, 1.0 - alpha / 2))


def chi2_two_sided(omega: float, dof: int) -> float:
    """Two-sided p value of a chi-square statistic: 2 min(P(X <= omega), P(X >= omega))."""
    return float(min(1.0, 2.0 * min(chdtr(dof, omega), chdtrc(dof, omega))))


def sidak_level(alpha: float, m: int) -> float:
    """Per-test level of m independent tests whose family has level alpha (Sidak):
    1 - (1 - alpha)^(1/m)."""
    return float(-np.expm1(np.log1p(-alpha) / m))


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


def snooping_truncation(alpha0: float, group: int = 3) -> float:
    """Expected v^T P v per redundancy left after data snooping of clean data, relative to 1.

    Snooping removes the groups with a normalised residual beyond k (:func:`snooping_critical_value`):
    the kept rows are normal variates truncated at +-k, whose mean square is
    tau = 1 - 2 k phi(k) / (2 Phi(k) - 1) (0.9954 for alpha0 = 0.001 and 3 rows).  Over 10^5
    observations that 0.5 % would fail a global test of correct a priori sd; the test divides
    Omega by tau.
    """
    k = snooping_critical_value(alpha0, group)
    phi = np.exp(-0.5 * k * k) / np.sqrt(2 * np.pi)
    return float(1.0 - 2.0 * k * phi / (2.0 * ndtr(k) - 1.0))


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


# --- variance components ---------------------------------------------------------------------------

@dataclass(frozen=True)
class VarianceComponents:
    """Estimated variance factors of observation groups (Helmert, Foerstner's iteration).

    The a posteriori sd of an observation of group g is ``factor[g]`` times its a priori sd.
    """

    variance: np.ndarray  # (G,) variance factors s_g^2
    redundancy: np.ndarray  # (G,) partial redundancies r_g = sum of the redundancy numbers of group g

    @property
    def factor(self) -> np.ndarray:
        """sd factors s_g."""
        s: FloatArray = np.sqrt(self.variance)
        return s

    @property
    def variance_sd(self) -> np.ndarray:
        """sd of the variance factors, s_g^2 sqrt(2 / r_g) (the estimator is a chi-square
        with r_g degrees of freedom scaled by s_g^2 / r_g); inf without redundancy."""
        r = self.redundancy
        return np.where(r > 0, self.variance * np.sqrt(2.0 / np.where(r > 0, r, 1.0)), np.inf)

    @property
    def factor_sd(self) -> np.ndarray:
        """sd of the sd factors by linear propagation: s_g / sqrt(2 r_g)."""
        r = self.redundancy
        return np.where(r > 0, self.factor / np.sqrt(2.0 * np.where(r > 0, r, 1.0)), np.inf)


def _component_sums(v: np.ndarray, r: np.ndarray, group: np.ndarray,
                    n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Per group: v^T v and the partial redundancy sum(r_i)."""
    return (np.bincount(group, weights=v * v, minlength=n_groups),
            np.bincount(group, weights=r, minlength=n_groups))


def estimate_components(Aw: np.ndarray, lw: np.ndarray, param: Parameterisation, f: float,
                        tol: float, group: np.ndarray, n_groups: int, iterations: int = 30,
                        start: np.ndarray | None = None, rtol: float = 1e-5) -> VarianceComponents:
    """Variance components of observation groups (e.g. planimetric and height discrepancies).

    Iterated estimation s_g^2 <- s_g^2 (v_g^T P_g v_g / r_g), with v and the redundancy numbers
    r_i = 1 - h_ii of the solution weighted by 1/s_g^2 and r_g = sum_{i in g} r_i, until the
    ratios are 1 within ``rtol`` (Foerstner's form of Helmert's estimator; at convergence it is
    Helmert's).  Groups whose redundancy vanishes keep their factor.
    """
    s2 = np.ones(n_groups) if start is None else np.asarray(start, dtype=float).copy()
    red = np.zeros(n_groups)
    for _ in range(iterations):
        w = 1.0 / np.sqrt(s2[group])
        A, l = Aw * w[:, None], lw * w
        est = solve_normals(normals(A, l), param, f, tol)
        Qb = param.T @ est.cofactor @ param.T.T
        v = l - A @ est.base_values
        vv, red = _component_sums(v, 1.0 - _hat_diagonal(A, Qb), group, n_groups)
        if (v @ v) <= 1e-18 * (l @ l):
            break  # noise-free at rounding level: the residuals say nothing about the ratio
        live = red > 1e-9
        ratio = np.ones(n_groups)
        ratio[live] = vv[live] / red[live]
        new = s2 * ratio
        if not np.isfinite(new).all() or new.max() <= 0:
            break
        # a component at zero would get infinite weight: sd factors more than 10 apart are not
        # data but rounding or linearisation error (noise-free blocks)
        s2 = np.maximum(new, 1e-2 * new.max())
        if np.abs(ratio - 1).max() < rtol:
            break
    return VarianceComponents(s2, red)


def variance_components(Aw: np.ndarray, lw: np.ndarray, param: Parameterisation, f: float,
                        tol: float, group: np.ndarray, n_groups: int,
                        iterations: int = 30) -> np.ndarray:
    """The sd factors s_g of :func:`estimate_components` (the a posteriori sd of group g is
    s_g times its a priori sd)."""
    return estimate_components(Aw, lw, param, f, tol, group, n_groups, iterations).factor


# --- data snooping and reliability ---------------------------------------------------------------

#: non-centrality of Baarda's B method for alpha0 = 0.001 and power 0.80 (4.13)
DELTA0 = baarda_delta0(0.001, 0.20)
BETA0 = 0.20  # type II error of the reliability measures (power 0.80)


@dataclass(frozen=True)
class Snooping:
    """Data snooping of grouped observations (3 whitened rows per tie pair)."""

    keep: np.ndarray  # (g,) bool: the group is kept
    rejected: tuple[tuple[int, float, np.ndarray, np.ndarray], ...]  # (group, w, v_w (3,), r (3,)), in order
    threshold: float  # critical |w|
    redundancy: np.ndarray  # (3g,) redundancy numbers r_i = 1 - h_ii at the final solution (0 for rejected)
    sigma0: float | None  # final a posteriori sd of unit weight (of the rows weighted by the components)
    components: VarianceComponents | None = None  # estimated during the snooping, if asked for
    rounds: int = 1  # estimate-test rounds (variance components re-estimated after rejections)
    pair_components: PairComponents | None = None  # the same with 3 x 3 pair covariances


def _hat_diagonal(Aw: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """h_ii = a_i Q a_i^T for every whitened row (the redundancy is 1 - h_ii)."""
    # the row-wise sum over K by einsum: 1.5x faster than (Aw @ Q * Aw).sum(axis=1)
    h: FloatArray = np.einsum("ij,ij->i", Aw @ Q, Aw)
    return h


def snoop(Aw: np.ndarray, lw: np.ndarray, param: Parameterisation, f: float, tol: float,
          alpha0: float, keep: np.ndarray | None = None, max_rejections: int | None = None,
          group: int = 3, eligible: np.ndarray | None = None,
          components: np.ndarray | None = None, n_components: int = 0,
          start: np.ndarray | None = None, pair_cov: np.ndarray | None = None,
          pair_estimate: np.ndarray | None = None,
          pair_floor: np.ndarray | None = None, pair_hold: bool = True) -> Snooping:
    """Data snooping (Baarda; normalised with the a posteriori variance, i.e. Pope's tau variant,
    because the a priori weights of the discrepancies are often only relative).

    One test per group (a tie pair, ``group`` rows) at level ``alpha0``: the largest of its
    normalised residuals |w_i| = |v_i| / (s_c sqrt(r_i)) against
    :func:`snooping_critical_value` (Sidak over the rows of the group).  s_c^2 = v_c^T v_c / r_c
    is the a posteriori variance of the row's component c (one component, the usual sigma0^2,
    when ``components`` is None).  One group is rejected per step, the largest |w| first.

    Rows with r_i < 0.05 cannot be tested and are skipped, and so are groups not ``eligible``
    (already tested in another solution: testing twice doubles the false alarms).

    Cost: the solution is not repeated after a rejection; the cofactor matrix, the estimate, the
    residuals and the redundancy numbers are downdated by Sherman-Morrison-Woodbury on the
    group's rows a_g (M = I - a_g Q a_g^T, B = A Q a_g^T):
    Q' = Q + Q a_g^T M^-1 a_g Q,  v' = v + B M^-1 v_g,  h'_i = h_i + (B M^-1 B^T)_ii,
    which is O(n K) per rejection.  With ``components`` (row -> component index), the variance
    components are estimated first (:func:`estimate_components`), the rows weighted with them,
    the snooping run, and after rejections the components re-estimated and the snooping repeated,
    until a round rejects nothing (estimate, test, re-estimate); ``start``: starting variance
    factors of the components (e.g. pooled from the strips, for the block).

    With ``pair_cov`` (3, g, 3, 3) instead, each group's covariance is the 3 x 3 sum of the
    components xy, z and image relative to the given rows (:func:`estimate_pair_components`,
    those of ``pair_estimate`` estimated, ``pair_floor`` their floors, ``pair_hold`` whether one
    not significant is held there, ``start`` the starting factors): the rows are whitened pair
    by pair with the estimated covariance and tested as one component, and the components
    re-estimated after rejections in the same way.
    """
    n_groups = lw.size // group
    keep = np.ones(n_groups, dtype=bool) if keep is None else keep.copy()
    k = snooping_critical_value(alpha0, group)
    limit = n_groups if max_rejections is None else max_rejections
    comp = np.zeros(lw.size, dtype=int) if components is None else np.asarray(components)
    n_comp = 1 if components is None else n_components
    testable_groups = np.ones(n_groups, dtype=bool) if eligible is None else eligible
    rejected: list[Any] = []
    pc: PairComponents | None = None
    pair_start = None if start is None else np.asarray(start, dtype=float)
    vc = None if start is None or pair_cov is not None else VarianceComponents(np.asarray(start, dtype=float),
                                                       np.zeros(n_comp))
    rounds = 0
    while True:
        rounds += 1
        rows = np.repeat(keep, group)
        if components is not None:
            vc = estimate_components(Aw[rows], lw[rows], param, f, tol, comp[rows], n_comp,
                                     start=None if vc is None else vc.variance)
            w_row = 1.0 / np.sqrt(vc.variance[comp])
            A, l = Aw * w_row[:, None], lw * w_row
        elif pair_cov is not None:
            pc = estimate_pair_components(
                Aw[rows], lw[rows], pair_cov[:, keep], param, f, tol,
                np.ones(3, dtype=bool) if pair_estimate is None else pair_estimate,
                np.zeros(3) if pair_floor is None else pair_floor,
                start=pair_start if pc is None else pc.variance, hold=pair_hold)
            Fp, chol = pair_whitening(pair_cov, pc.variance)
            A, l = whiten_pairs(Fp, Aw, lw)
            w_row = np.ones(lw.size)
        else:
            A, l, w_row = Aw, lw, np.ones(lw.size)
        est = solve_normals(normals(A[rows], l[rows]), param, f, tol)
        Qb = param.T @ est.cofactor @ param.T.T
        x = est.base_values
        v = l - A @ x
        h = _hat_diagonal(A, Qb)
        dof = int(rows.sum()) - est.rank
        if dof <= 0:
            return Snooping(keep, tuple(rejected), k, np.where(rows, 1.0 - h, 0.0), None, vc, rounds,
                            pc)
        before = len(rejected)
        while True:
            rows = np.repeat(keep, group)
            r = np.where(rows, 1.0 - h, 0.0)
            vv, red = _component_sums(np.where(rows, v, 0.0), r, comp, n_comp)
            # a posteriori variance per component (1 with converged components, before any
            # rejection of this round); a component without redundancy cannot be tested
            s2 = np.full(n_comp, np.inf)
            live = red > 1e-9
            s2[live] = vv[live] / red[live]
            sigma0 = float(np.sqrt(vv.sum() / dof))
            testable = rows & (r > 0.05) & np.repeat(testable_groups, group) & np.isfinite(s2[comp])
            testable &= s2[comp] > 0
            w = np.zeros_like(v)
            w[testable] = v[testable] / np.sqrt(s2[comp[testable]] * r[testable])
            worst = int(np.argmax(np.abs(w)))
            if abs(w[worst]) <= k or len(rejected) >= limit or sigma0 == 0:
                break
            g = worst // group
            sl = slice(group * g, group * g + group)
            # residuals in the units of the given rows (before the component weights)
            given = v[sl] / w_row[sl] if pc is None else chol[g] @ v[sl]
            rejected.append((g, float(abs(w[worst])), given, r[sl].copy()))
            keep[g] = False
            # downdate (Sherman-Morrison-Woodbury on the group's rows), no new solution
            ag = A[sl]
            Qa = Qb @ ag.T  # (K, group)
            B = A @ Qa  # (n, group)
            M = np.eye(group) - B[sl]
            Minv_vg = np.linalg.solve(M, v[sl])
            Minv_Bt = np.linalg.solve(M, B.T)  # (group, n)
            v = v + B @ Minv_vg
            h = h + (B * Minv_Bt.T).sum(axis=1)
            Qb = Qb + Qa @ np.linalg.solve(M, Qa.T)
            dof -= group
            if dof <= 0:
                rows = np.repeat(keep, group)
                return Snooping(keep, tuple(rejected), k, np.where(rows, 1.0 - h, 0.0), None, vc,
                                rounds, pc)
        rows = np.repeat(keep, group)
        r = np.where(rows, 1.0 - h, 0.0)
        estimated = components is not None or pair_cov is not None
        if not estimated or len(rejected) == before or len(rejected) >= limit or rounds >= 20:
            return Snooping(keep, tuple(rejected), k, r, sigma0, vc, rounds, pc)


def minimal_detectable_blunder(redundancy: np.ndarray, sd: np.ndarray, s0: float,
                               delta0: float = DELTA0) -> np.ndarray:
    """Baarda's internal reliability: MDB = delta0 s0 sd / sqrt(r) (same unit as sd; inf where
    r ~ 0: a blunder there cannot be detected)."""
    r = np.asarray(redundancy, dtype=float)
    ok = r > 1e-6
    return np.where(ok, delta0 * s0 * sd / np.sqrt(np.where(ok, r, 1.0)), np.inf)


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


# --- variance components of correlated tie pairs (image noise) ----------------------------------

@dataclass(frozen=True)
class PairComponents:
    """Variance factors s_k of a pair covariance Sigma_p = sum_k s_k V_k,p (3 x 3 blocks per tie
    pair; k = xy, z, image), estimated or held (:func:`estimate_pair_components`)."""

    variance: np.ndarray  # (3,) s_k
    cov: np.ndarray  # (3, 3) covariance of the free s_k (2 S^-1; zero rows for the others)
    free: np.ndarray  # (3,) bool: estimated and significant
    estimated: np.ndarray  # (3,) bool: asked to be estimated (the others given)
    share: np.ndarray  # (3,) s_k tr(R U_k): the redundancy of the rows taken by component k
    iterations: int = 0

    @property
    def variance_sd(self) -> np.ndarray:
        """sd of s_k (0 where not free)."""
        out: FloatArray = np.sqrt(np.abs(np.diag(self.cov)))
        return out

    @property
    def factor(self) -> np.ndarray:
        s: FloatArray = np.sqrt(self.variance)
        return s

    @property
    def factor_sd(self) -> np.ndarray:
        """sd of sqrt(s_k) by the delta method, sd(s_k) / (2 sqrt(s_k))."""
        out: FloatArray = self.variance_sd / (2.0 * np.sqrt(np.maximum(self.variance, 1e-300)))
        return out

    @property
    def redundancy(self) -> np.ndarray:
        """Effective redundancy 2 s_k^2 / Var(s_k) of each free component (0 for the others)."""
        var = np.diag(self.cov)
        out: FloatArray = np.where(self.free & (var > 0),
                                   2.0 * self.variance ** 2 / np.where(var > 0, var, 1.0), 0.0)
        return out


def cholesky3(a: np.ndarray) -> np.ndarray:
    """Lower Cholesky factors of a stack (g, 3, 3) of positive definite matrices, in closed
    form (np.linalg.cholesky loops in C per matrix: many times slower for 3 x 3 stacks)."""
    out = np.zeros_like(a)
    with np.errstate(invalid="ignore", divide="ignore"):
        l00 = np.sqrt(a[:, 0, 0])
        l10, l20 = a[:, 1, 0] / l00, a[:, 2, 0] / l00
        l11 = np.sqrt(a[:, 1, 1] - l10 * l10)
        l21 = (a[:, 2, 1] - l20 * l10) / l11
        l22 = np.sqrt(a[:, 2, 2] - l20 * l20 - l21 * l21)
    if not (np.isfinite(l22).all() and (l22 > 0).all() and (l11 > 0).all() and (l00 > 0).all()):
        raise np.linalg.LinAlgError("a pair covariance is not positive definite")
    out[:, 0, 0], out[:, 1, 0], out[:, 2, 0] = l00, l10, l20
    out[:, 1, 1], out[:, 2, 1], out[:, 2, 2] = l11, l21, l22
    return out


def inverse_lower3(c: np.ndarray) -> np.ndarray:
    """Inverses of a stack (g, 3, 3) of lower triangular matrices, in closed form."""
    out = np.zeros_like(c)
    i00, i11, i22 = 1.0 / c[:, 0, 0], 1.0 / c[:, 1, 1], 1.0 / c[:, 2, 2]
    out[:, 0, 0], out[:, 1, 1], out[:, 2, 2] = i00, i11, i22
    out[:, 1, 0] = -c[:, 1, 0] * i00 * i11
    out[:, 2, 1] = -c[:, 2, 1] * i11 * i22
    out[:, 2, 0] = (c[:, 1, 0] * c[:, 2, 1] - c[:, 1, 1] * c[:, 2, 0]) * i00 * i11 * i22
    return out


def pair_whitening(V: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """F (g, 3, 3) with F Sigma_p F^T = I and its inverse, the Cholesky factor of
    Sigma_p = sum_k s_k V[k, p] (V: (3, g, 3, 3))."""
    sigma = s[0] * V[0] + s[1] * V[1] + s[2] * V[2]
    chol = cholesky3(sigma)
    return inverse_lower3(chol), chol


def whiten_pairs(F: np.ndarray, Aw: np.ndarray, lw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows (3 per pair) multiplied pair by pair by F (g, 3, 3)."""
    g = F.shape[0]
    A = (F @ Aw.reshape(g, 3, -1)).reshape(3 * g, -1)
    l = (F @ lw.reshape(g, 3, 1)).reshape(-1)
    return A, l


def estimate_pair_components(Aw: np.ndarray, lw: np.ndarray, V: np.ndarray,
                             param: Parameterisation, f: float, tol: float,
                             estimate: np.ndarray, floor: np.ndarray,
                             start: np.ndarray | None = None, iterations: int = 30,
                             rtol: float = 1e-3, hold: bool = True) -> PairComponents:
    """Variance factors of tie pairs whose 3 x 3 covariance is a sum of components,
    Sigma_p = sum_k s_k V_k,p (rows ``Aw``, ``lw`` relative to which V is given: V = I at s = 1
    for a priori whitened rows).

    Helmert's estimate with full 3 x 3 blocks: with the rows whitened pair by pair
    (F Sigma_p F^T = I), U_k = F V_k F^T, the whitened residuals v and the hat blocks H_p of the
    pairs,

        q_k = sum_p v_p^T U_k,p v_p,   r_k = sum_p tr((I - H_p) U_k,p),
        S_ab = sum_p tr((I - H_p) U_a,p (I - H_p) U_b,p)

    (the off-diagonal hat blocks, of the order of parameters / pairs, neglected), the free s
    move by S^-1 (q - r) until q = r: the fixed point of Foerstner's s_k <- s_k v^T P V_k P v /
    tr(R V_k P) generalised to the 3 x 3 blocks (unbiased: E q_k = r_k), reached in a few steps
    where that iteration creeps.  The covariance of the s_k is 2 S^-1.  A
    component that would fall below its ``floor`` is held there for the step; after convergence
    one whose estimate is under twice its sd, or under four times its floor, is not significant:
    held at its floor and the others re-estimated (noise-free data would drive a component to
    zero).  Components not in ``estimate`` keep their ``start`` (default 1).  Without ``hold``
    (small solutions, e.g. one strip, where a real component can miss the test) every component
    keeps its estimate.
    """
    est_mask = np.asarray(estimate, dtype=bool)
    low = np.asarray(floor, dtype=float)
    s = np.ones(3) if start is None else np.asarray(start, dtype=float).copy()
    s = np.where(est_mask, np.maximum(s, low), s)
    free = est_mask.copy()
    g = lw.size // 3
    eye = np.eye(3)
    total = 0
    S = np.eye(3)
    share = np.zeros(3)
    for _ in range(3):
        for _ in range(iterations):
            total += 1
            F, _ = pair_whitening(V, s)
            A, l = whiten_pairs(F, Aw, lw)
            sol = solve_normals(normals(A, l), param, f, tol)
            Qb = param.T @ sol.cofactor @ param.T.T
            v = (l - A @ sol.base_values).reshape(g, 3)
            A3 = A.reshape(g, 3, -1)
            Rb = eye - (A @ Qb).reshape(g, 3, -1) @ A3.transpose(0, 2, 1)
            U = F[None] @ V @ F.transpose(0, 2, 1)[None]  # (3, g, 3, 3)
            RU = Rb[None] @ U
            r = np.trace(RU, axis1=2, axis2=3).sum(axis=1)
            q = (v[None] * (U @ v[None, :, :, None])[..., 0]).sum(axis=(1, 2))
            flat = RU.reshape(3, -1)
            S = flat @ RU.transpose(0, 1, 3, 2).reshape(3, -1).T
            S = 0.5 * (S + S.T)
            share = s * r
            if float((v * v).sum()) <= 1e-18 * float(l @ l) or not free.any():
                break  # noise-free at rounding level, or nothing to estimate
            # the step s + S^-1 (q - r) on the free components (S is the derivative of
            # E q - r in s): its fixed point q = r is Foerstner's, unbiased with the hat blocks
            # (S s = q would be biased by their neglected off-diagonal part)
            new = s.copy()
            ff = np.ix_(free, free)
            new[free] = s[free] + np.linalg.solve(S[ff], (q - r)[free])
            if not (np.isfinite(new).all() and (new[free] > 0.25 * s[free]).all()
                    and (new[free] < 4.0 * s[free]).all()):
                # far from the fixed point (a blunder, a poor start): Foerstner's own step,
                # s_k q_k / r_k, which keeps every factor positive and moves it by its own data
                # (the step above can throw a component to its floor, where the significance
                # test would then hold it)
                live = free & (r > 1e-9)
                new = np.where(live, s * q / np.where(live, r, 1.0), s)
            new = np.where(free, np.maximum(new, low), s)
            if not np.isfinite(new).all():
                break
            # converged when no component moves by more than rtol of its value (one at its
            # floor does not move)
            done = bool((np.abs(new - s) <= rtol * np.maximum(new, s)).all())
            s = new
            if done:
                break
        cov = np.zeros((3, 3))
        if free.any():
            cov[np.ix_(free, free)] = 2.0 * np.linalg.inv(S[np.ix_(free, free)])
        sd = np.sqrt(np.abs(np.diag(cov)))
        weak = free & ((s < 2.0 * sd) | (s < 4.0 * low))
        if not weak.any() or not hold:
            return PairComponents(s, cov, free, est_mask, share, total)
        s = np.where(weak, low, s)
        free = free & ~weak
    cov = np.zeros((3, 3))
    if free.any():
        cov[np.ix_(free, free)] = 2.0 * np.linalg.inv(S[np.ix_(free, free)])
    return PairComponents(s, cov, free, est_mask, share, total)
