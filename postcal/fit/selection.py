"""Which parameters to estimate, and the named tables of the estimates.

:func:`choose` picks the parameter set of a solution from its normal equations (the configured
list, the paper's nine, or the automatic choice, optionally reduced to the significant ones);
:func:`parameter_table` names the estimates, the base parameters they leave out and the
derived pd/ps; :func:`with_leakage` notes how much of each left-out parameter an estimate
absorbs.  :class:`Setup` is what all of them take besides the normal equations.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..config import ANGLE_UNITS, Config
from ..core.parameters import (
    Parameterisation,
    base_names,
    named_column,
    paper_nine,
    parameterisation,
    unit_of,
)
from ..results.records import ParameterResult, Status
from ..stats.distributions import t_critical, t_criticals
from ..stats.estimability import describe_null, select_auto
from ..stats.normals import (
    Estimate,
    Normals,
    StackedEstimate,
    residual_ss,
    solve_normals,
    strength,
)

__all__ = ["Setup", "choose", "parameter_table", "parameter_tables", "with_leakage"]


@dataclass(frozen=True)
class Setup:
    """The configuration and the focal length (mm): what choosing and solving the parameters
    takes besides the normal equations (the focal length scales the p parameters against the
    angles in the rank decisions)."""

    config: Config
    focal_length: float

    @property
    def rows(self) -> int:
        """Rows of the p field (the row sets of the p parameters)."""
        return self.config.p_field.rows

    @property
    def tolerance(self) -> float:
        """Relative rank tolerance."""
        return self.config.estimation.rank_tolerance

    def solve(self, neq: Normals, param: Parameterisation) -> Estimate:
        """The estimate of ``param`` from ``neq``."""
        return solve_normals(neq, param, self.focal_length, self.tolerance)


def choose(neq: Normals, setup: Setup) -> Parameterisation:
    """The parameter set of a solution with normal equations ``neq`` (``estimation.params``)."""
    rows, tol, f = setup.rows, setup.tolerance, setup.focal_length
    params = setup.config.estimation.params
    if params == "auto":
        return select_auto(neq.rank_matrix, rows, f, tol)
    if params == "auto-significant":
        return significant(neq, select_auto(neq.rank_matrix, rows, f, tol), setup)
    if params == "paper":
        return parameterisation(paper_nine(rows), rows)
    return parameterisation(list(params), rows)


def significant(neq: Normals, param: Parameterisation, setup: Setup) -> Parameterisation:
    """Backward elimination by t tests: drop the parameter of smallest |t| while it is not
    significant at ``alpha`` (two-sided), re-solving after each removal."""
    alpha = setup.config.estimation.alpha
    names = list(param.names)
    dropped: list[str] = []
    while names:
        param = replace(Parameterisation.of(names, setup.rows), dropped=tuple(dropped))
        est = setup.solve(neq, param)
        dof = neq.n_obs - est.rank
        if dof <= 0:
            return param
        s0 = np.sqrt(residual_ss(neq, est) / dof)
        t = np.abs(est.values) / np.maximum(s0 * np.sqrt(np.diag(est.cofactor)), 1e-300)
        t[~est.estimable] = np.inf
        worst = int(np.argmin(t))
        if t[worst] >= t_critical(alpha, dof):
            return param
        dropped.append(names.pop(worst))
    return replace(Parameterisation.of(names, setup.rows), dropped=tuple(dropped))


def parameter_table(est: Estimate, sigma0: float | None, cfg: Config,
                    dof: int = 0) -> tuple[ParameterResult, ...]:
    """Named results: the chosen parameters, the base ones they leave out, derived pd/ps."""
    s0 = sigma0 if sigma0 is not None else np.nan
    out = _chosen(est, sigma0, cfg, dof) + _left_out(est, cfg)
    out += _derived(out, est, s0, sigma0 is not None)
    return tuple(out)


def _chosen(est: Estimate, sigma0: float | None, cfg: Config, dof: int) -> list[ParameterResult]:
    """The rows of the chosen parameters: estimated (value, sd, significance) or not."""
    names = est.param.names
    t_crit = t_critical(cfg.estimation.alpha, dof) if dof > 0 else np.inf
    undetermined = describe_null(est.null_space, names) if est.null_space.size else []
    out = []
    s0 = sigma0 if sigma0 is not None else np.nan
    for i, name in enumerate(names):
        if est.estimable[i]:
            sd = float(s0 * np.sqrt(est.cofactor[i, i])) if sigma0 is not None else None
            sig = (bool(abs(est.values[i]) > sd * t_crit) if sd and dof > 0 else None)
            tie = _tie_note(name)
            p = ParameterResult(name, float(est.values[i]), sd, unit_of(name),
                                Status.TIED if tie else Status.ESTIMATED, tie, sig)
            out.append(p if est.strength is None else
                       weak(p, float(est.strength[i]), cfg.estimation.rank_tolerance))
        else:
            out.append(ParameterResult(name, None, None, unit_of(name), Status.NOT_ESTIMABLE,
                                       "the data do not determine: " + "; ".join(undetermined)))
    return out


def _left_out(est: Estimate, cfg: Config) -> list[ParameterResult]:
    """The rows of the base parameters the chosen set leaves out (held at 0)."""
    return _left_out_rows(est.param, cfg)


# what a parameter of each kind typically amounts to (rad; um): leakages smaller than a fifth of
# the estimate's own typical size per typical size of the missing one are not worth a note
_TYPICAL = {"rad": 1e-4, "um": 5.0}
WEAK = 3.0  # determined below this many rank tolerances: estimated, with a note that it is weak


def with_leakage(table: tuple[ParameterResult, ...], est: Estimate, N: np.ndarray,
                 cfg: Config) -> tuple[ParameterResult, ...]:
    """Mark every estimate that absorbs base parameters held at 0 as ``combined``, with its
    estimand in named terms and a note of how much of each it absorbs.

    A base parameter b left out (not estimable, or not in the list) is assumed 0; if it is not,
    the estimates move by g b with g = Q T^T N e_b (Q the cofactor of the chosen parameters, N
    the base normal matrix): in a free datum, for example, pa2 then stands for pa2 - pa13.
    """
    rows = cfg.p_field.rows
    missing = [p.name for p in table if p.status in (Status.NOT_ESTIMABLE, Status.FIXED)
               and p.name in base_names(rows)]
    if not missing or not est.estimable.any():
        return table
    T = est.param.T
    cols = np.column_stack([named_column(b, rows) for b in missing])
    G = est.cofactor @ (T.T @ N @ cols)  # (k, missing)
    own = np.abs(T.T @ cols) > 0  # the rows a tied parameter stands for (pa13: pa1, pa3)
    tie_of = _ties(est.param.names, missing, own)
    index = {n: i for i, n in enumerate(est.param.names)}
    out = []
    for p in table:
        i = index.get(p.name)
        if p.status is Status.DERIVED:
            out.append(_derived_leakage(p, index, est.estimable, G, own, missing, cfg, tie_of))
            continue
        if not p.status.is_unknown or i is None or not est.estimable[i]:
            out.append(p)
            continue
        out.append(combined(p, _absorbed(p.unit, G[i], missing, own[i]), cfg.display.angle_unit,
                            tie_of))
    return tuple(out)


def _derived_leakage(p: ParameterResult, index: Mapping[str, int], estimable: np.ndarray,
                     G: np.ndarray, own: np.ndarray, missing: list[str], cfg: Config,
                     tie_of: Mapping[str, str]) -> ParameterResult:
    """A derived pd = (pa + pb)/2 or ps = (pa - pb)/2 of estimates that absorb parameters held
    at 0 absorbs the same combination of them (g = (g_pa +- g_pb)/2): it stays ``derived``, with
    that estimand and note, and without a significance (it is not the parameter alone)."""
    a, b = index.get("pa" + p.name[2:]), index.get("pb" + p.name[2:])
    if a is None or b is None or not (estimable[a] and estimable[b]):
        return p
    sign = 1.0 if p.name.startswith("pd") else -1.0
    parts = _absorbed(p.unit, 0.5 * (G[a] + sign * G[b]), missing, own[a] | own[b])
    if not parts:
        return p
    c = combined(p, parts, cfg.display.angle_unit, tie_of)
    return replace(c, status=Status.DERIVED, significant=None)


def _ties(names: tuple[str, ...], missing: list[str], own: np.ndarray) -> dict[str, str]:
    """The tied parameter of ``names`` that each left-out base parameter is a row of."""
    return {missing[j]: names[i] for i, j in zip(*np.nonzero(own))}


def _absorbed(unit: str, g_row: np.ndarray, missing: list[str],
              own: np.ndarray) -> list[tuple[str, float]]:
    """(b, g) for the left-out base parameters b that an estimate in ``unit`` absorbs
    noticeably (``g_row``: its row of G, in base units per base unit), but for its own rows
    (``own``: a tied pa13 stands for pa1 and pa3; it does not absorb them)."""
    return [(b, float(g_row[j])) for j, b in enumerate(missing)
            if not own[j] and abs(g_row[j]) * _TYPICAL[unit_of(b)] / _TYPICAL[unit] > 0.2]


def combined(p: ParameterResult, parts: list[tuple[str, float]], unit: str,
             tie_of: Mapping[str, str] | None = None) -> ParameterResult:
    """``p`` as a combination (status ``combined``) of itself and the base parameters held at 0
    that it absorbs (``parts``: (b, g), base units; ``tie_of``: the tied parameter of the set
    whose row a left-out b is, pa13 of pa1), with the note of how much of each and the estimand
    in named terms (display units: ``unit`` for angles, um); ``p`` where it absorbs none."""
    if not parts:
        return p
    scale = ANGLE_UNITS[unit]
    shown = unit if p.unit == "rad" else p.unit
    terms = []
    for b, g in parts:
        ub = unit_of(b)
        value = g * (scale if p.unit == "rad" else 1.0) / (scale if ub == "rad" else 1.0)
        per = unit if ub == "rad" else ub
        terms.append((b, value, f"{value:+.2g} {shown} per {per} of {b}",
                      "" if per == shown else f" {shown}/{per}"))
    note = "absorbs the base parameters held at 0: " + ", ".join(t[2] for t in terms)
    estimand, held = _estimand(p.name, terms, tie_of or {})
    return replace(p, status=Status.COMBINED, note=f"{p.note}; {note}" if p.note else note,
                   estimand=estimand, absorbs=held)


def _estimand(name: str, terms: list[tuple[str, float, str, str]],
              tie_of: Mapping[str, str]) -> tuple[str, tuple[str, ...]]:
    """'phi2 + 0.57 mgon/um x (pa1 + pa3)': the name and each absorbed parameter with its
    coefficient (2 significant digits), the parameters of one printed coefficient together;
    and what is held at 0 for it: the parameters, or for the rows of one tied parameter their
    difference (pa13 in the set: omega2 - 0.58 mgon/um x (pa1 - pa3), pa1 - pa3 held at 0)."""
    groups: dict[tuple[str, str, str], list[tuple[str, str]]] = {}
    for b, value, _, per in terms:
        coef, tie = f"{value:+.2g}", tie_of.get(b, "")
        # the rows of one tie go together whatever their signs (they enter as a difference)
        key = (coef[1:], per, tie) if tie else (coef, per, "")
        groups.setdefault(key, []).append((coef[0], b))
    out, held = name, []
    for (coef, per, tie), members in groups.items():
        mag = coef if tie else coef[1:]
        lead = members[0][0]
        inner = members[0][1] + "".join(
            f" {'+' if sign == lead else '-'} {b}" for sign, b in members[1:])
        what = inner if len(members) == 1 else f"({inner})"
        out += f" {lead} {'' if mag == '1' and not per else mag + per + ' x '}{what}"
        held += [inner] if tie and len(members) > 1 else [b for _, b in members]
    return out, tuple(held)


def weak(p: ParameterResult, strength: float, tol: float) -> ParameterResult:
    """``p`` with a note where its direction is determined but weakly: a relative singular value
    below :data:`WEAK` times the rank tolerance (estimated all the same: its sd says how well)."""
    if not 0 < strength < WEAK * tol:
        return p
    note = (f"weakly determined by this geometry and control (relative singular value "
            f"{strength:.2g}, rank tolerance {tol:g}): read it with its sd")
    return replace(p, note=f"{p.note}; {note}" if p.note else note)


def _tie_note(name: str) -> str:
    digits = name[2:]
    if name[:2] in ("pa", "pb", "pd", "ps") and len(digits) > 1:
        return f"rows {', '.join(digits)} tied ({' = '.join(name[:2] + d for d in digits)} assumed)"
    return ""


def _derived(params: list[ParameterResult], est: Estimate, s0: float, have_sd: bool) -> list[Any]:
    """pd = (pa + pb)/2 and ps = (pa - pb)/2 where both pa and pb of a row set are estimated."""
    names = est.param.names
    done = {p.name for p in params if p.status.is_unknown}
    out = []
    for name in names:
        if not name.startswith("pa") or name not in done or "pb" + name[2:] not in done:
            continue
        i, j = names.index(name), names.index("pb" + name[2:])
        for kind, sign in (("pd", 1.0), ("ps", -1.0)):
            g = np.zeros(len(names))
            g[i], g[j] = 0.5, 0.5 * sign
            sd = float(s0 * np.sqrt(g @ est.cofactor @ g)) if have_sd else None
            out.append(ParameterResult(kind + name[2:], float(g @ est.values), sd, "um",
                                       Status.DERIVED, f"derived from {name} and pb{name[2:]}"))
    return out


def parameter_tables(est: StackedEstimate, sigma0: list[float | None], dof: np.ndarray,
                     N: np.ndarray, cfg: Config) -> list[tuple[ParameterResult, ...] | None]:
    """:func:`parameter_table` and :func:`with_leakage` of every solution of a stack (one
    parameterisation; ``sigma0`` and ``dof`` per solution, N (S, K, K) their base normal
    matrices) whose parameters are all estimable, as arrays: the same rows, values, sd,
    significance and notes (the text of the notes that depend only on the parameter set made
    once); None for a solution with a parameter not estimable (its table is made on its own).
    """
    param = est.param
    names, T = param.names, param.T
    S, k = est.values.shape
    out: list[tuple[ParameterResult, ...] | None] = [None] * S
    ok = est.estimable.all(axis=1) if k else np.zeros(S, dtype=bool)
    if not ok.any():
        return out
    alpha = cfg.estimation.alpha
    have = np.array([s is not None for s in sigma0])
    s0 = np.array([np.nan if s is None else s for s in sigma0])
    good = dof > 0
    t_crit = np.full(S, np.inf)
    if good.any():
        t_crit[good] = t_criticals(alpha, dof[good])
    diagQ = np.diagonal(est.cofactor, axis1=1, axis2=2)
    sd = s0[:, None] * np.sqrt(diagQ)
    sig = np.abs(est.values) > sd * t_crit[:, None]
    ties = [_tie_note(n) for n in names]
    units = [unit_of(n) for n in names]
    left = _left_out_rows(param, cfg)
    missing = [p.name for p in left if p.name in base_names(cfg.p_field.rows)]
    rel = G = own = None
    tie_of: dict[str, str] = {}
    if missing:
        cols = np.column_stack([named_column(b, cfg.p_field.rows) for b in missing])
        G = est.cofactor @ (T.T @ N @ cols)  # (S, k, missing)
        own = np.abs(T.T @ cols) > 0  # (k, missing) the rows a tied parameter stands for
        tie_of = _ties(names, missing, own)
        typical = np.array([[_TYPICAL[unit_of(b)] / _TYPICAL[u] for b in missing] for u in units])
        rel = (np.abs(G) * typical[None] > 0.2 * (1 - 1e-9)) & ~own[None]  # _absorbed decides
    # the derived pd, ps of the row sets with pa and pb both estimated
    derived = [(name, names.index(name), names.index("pb" + name[2:])) for name in names
               if name.startswith("pa") and "pb" + name[2:] in names]
    values, sds, sigs = est.values.tolist(), sd.tolist(), sig.tolist()
    unit, tol = cfg.display.angle_unit, cfg.estimation.rank_tolerance
    power = strength(est.vectors, est.singular_values, est.kept, est.estimable)
    for j in np.flatnonzero(ok):
        rows: list[ParameterResult] = []
        for i, name in enumerate(names):
            s_ij = sds[j][i] if have[j] else None
            p = weak(ParameterResult(
                name, values[j][i], s_ij, units[i], Status.TIED if ties[i] else Status.ESTIMATED,
                ties[i], bool(sigs[j][i]) if s_ij and dof[j] > 0 else None), power[j, i], tol)
            if rel is not None and G is not None and own is not None and rel[j, i].any():
                p = combined(p, _absorbed(units[i], G[j, i], missing, own[i]), unit, tie_of)
            rows.append(p)
        rows += left
        for name, a, b in derived:
            for kind, sign in (("pd", 1.0), ("ps", -1.0)):
                g = np.zeros(k)
                g[a], g[b] = 0.5, 0.5 * sign
                s_d = float(s0[j] * np.sqrt(g @ est.cofactor[j] @ g)) if have[j] else None
                d = ParameterResult(kind + name[2:], float(g @ est.values[j]), s_d, "um",
                                    Status.DERIVED, f"derived from {name} and pb{name[2:]}")
                if G is not None and own is not None:
                    d = _derived_leakage(d, {name: a, "pb" + name[2:]: b}, np.ones(k, bool),
                                         G[j], own, missing, cfg, tie_of)
                rows.append(d)
        out[j] = tuple(rows)
    return out


@functools.lru_cache(maxsize=64)
def _left_out_cached(names: tuple[str, ...], rows: int, explicit: bool,
                     dropped: tuple[str, ...]) -> tuple[ParameterResult, ...]:
    param = Parameterisation.of(names, rows)
    out = []
    for base in base_names(rows):
        if base in names:
            continue
        col = named_column(base, rows)
        carriers = [n for j, n in enumerate(names) if abs(param.T[:, j] @ col) > 0]
        tested = [d for d in dropped if abs(named_column(d, rows) @ col) > 0]
        if explicit:
            note = (f"enters through {', '.join(carriers)}" if carriers
                    else "not in the parameter list: held at 0")
            out.append(ParameterResult(base, None, None, unit_of(base), Status.FIXED, note))
        elif tested and not carriers:  # determined, but removed by the t tests
            as_ = "" if tested == [base] else f" (as {', '.join(tested)})"
            out.append(ParameterResult(
                base, None, None, unit_of(base), Status.FIXED,
                f"not significant{as_}: removed by the t tests of params auto-significant, "
                "held at 0"))
        else:
            note = (f"not separable: estimated only as {', '.join(carriers)}" if carriers
                    else "not determined by these data: held at 0")
            out.append(ParameterResult(base, None, None, unit_of(base), Status.NOT_ESTIMABLE, note))
    return tuple(out)


def _left_out_rows(param: Parameterisation, cfg: Config) -> list[ParameterResult]:
    """:func:`_left_out` of a parameter set (made once per set: it does not depend on the
    values).  An explicit list holds what it leaves out (fixed); ``auto`` leaves out what the
    data do not determine (not estimable), ``auto-significant`` also what its t tests removed
    (fixed, with a note saying so)."""
    explicit = cfg.estimation.params not in ("auto", "auto-significant")
    return list(_left_out_cached(tuple(param.names), cfg.p_field.rows, explicit, param.dropped))
