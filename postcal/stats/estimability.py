"""Estimability: which named parameters the data determine (docs/method.md section 5, the
selection ``auto``), and the undetermined combinations in named terms.

A set is estimable when the smallest singular value of its column-scaled design, relative to
the largest of the full base design (:func:`postcal.stats.normals.reference_eigenvalue`),
exceeds ``tol``; the stacked forms decide S groups (e.g. strips) at once.
"""

from __future__ import annotations

import numpy as np

from ..core.parameters import Parameterisation, base_names, candidate_groups
from .normals import (
    Normals,
    reference_eigenvalue,
    relative_singular_values,
    scaled_spectrum,
    stacked_reference_eigenvalue,
)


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
