"""The printed summaries of ``postcal predict``, each rendered from its JSON mapping alone
(the conventions of :mod:`postcal.report.text`): ``block`` (the a priori sd of each parameter,
the leakage of unmodelled effects, the planned schemes), ``polynomial`` (Q_xi, D_v, K_V, G_u_xi,
formula (26)) and ``resection`` (sd, correlations, Q_xi (14), G_xi_x and G_xi_y, (26)).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..config import ANGLE_UNITS
from ..core.parameters import RO_NAMES
from ..stats.accuracy import EO_NAMES, parse_term
from .text import WIDTH, decimals, display_scale, wrap


def _unit_scale(name: str, angle_unit: str) -> float:
    return display_scale("rad" if name in RO_NAMES else "um", angle_unit)[0]


LEAKAGE_SHOWN = 0.01  # leakage below this (display units) is not listed


def render_prediction(rep: dict[str, Any]) -> str:
    """The printed summary of ``postcal predict block``.

    Leakage: the bias of each estimate caused by one unit of the effect (named with its size),
    in the estimate's display unit; values below :data:`LEAKAGE_SHOWN` are counted, not listed.
    The scheme table of a planned block has every parameter, angles and p terms in two blocks of
    columns.
    """
    unit = rep["config"]["display"]["angle_unit"]
    lines = [f"postcal predict block: {rep['source']}"]
    lines += wrap("a priori sd from the sd of a model coordinate (model.sd_xy, sd_z; a "
                  "discrepancy has sqrt(2) times it)", "")
    for key in ("direct", "rigorous"):
        m = rep.get(key)
        if not m:
            continue
        lines += ["", f"[[{key.capitalize()} method]]", f"  {'name':<8}{'sd':>10}  unit"]
        for n, sd in m["sd"].items():
            k, u = display_scale("rad" if n in RO_NAMES else "um", unit)
            v = None if sd is None else sd * k
            txt = "-" if v is None else f"{v:.{decimals(v)}f}"
            lines.append((f"  {n:<8}{txt:>10}  {u:<5}" + ("" if sd is not None else " not estimable"))
                         .rstrip())
        lines += wrap(f"not determined separately: {', '.join(m['not_estimable']) or 'none'}")
        lines += wrap(f"leakage: bias of each estimate per unit of an unmodelled effect (angles "
                      f"{unit}, p um; |bias| < {LEAKAGE_SHOWN} not listed)")
        for eff, g in m["leakage"].items():
            cells, small = [], 0
            for n, v in g.items():
                k, u = display_scale("rad" if n in RO_NAMES else "um", unit)
                if abs(v * k) < LEAKAGE_SHOWN:
                    small += abs(v) > 0
                    continue
                cells.append(f"{n} {v * k:+.3g} {u}")
            if small:
                cells.append(f"{small} below {LEAKAGE_SHOWN}")
            lines += wrap(f"{eff}: " + (", ".join(cells) if cells else "none"), "    ", "      ")
        worst = [(abs(v), t, n) for t, g in m.get("wrong_y_convention", {}).items()
                 for n, v in g.items() if (t in RO_NAMES) == (n in RO_NAMES)]
        if worst:
            v, t, n = max(worst)
            lines += wrap(f"model formed with the other Y convention: largest leakage {v:.3g} "
                          f"{unit}/{unit if t in RO_NAMES else 'um'} of the true {t} into {n} "
                          "(full matrix in the JSON report)", "    ", "      ")
    if rep.get("schemes"):
        lines += ["", f"[[Schemes]] a priori sd of the planned block (angles {unit}, p um; "
                      "-: not estimated)"]
        names: list[str] = []
        for sch in rep["schemes"]:
            for meth in ("direct", "rigorous"):
                names += [n for n in sch[meth] if n not in names]
        groups = [[n for n in names if n in RO_NAMES],
                  sorted((n for n in names if n not in RO_NAMES), key=lambda n: (n[:2], n[2:]))]
        lead = 2 + 5 + 11 + 10 + 9
        per = max(1, (WIDTH - lead) // 8)
        chunks = [g[i:i + per] for g in groups for i in range(0, len(g), per) if g]
        for ci, chunk in enumerate(chunks):
            if ci:
                lines.append("")
            lines.append(f"  {'rows':>4} {'pairs':<10} {'control':<9} {'method':<8}"
                         + "".join(f"{n:>8}" for n in chunk))
            for sch in rep["schemes"]:
                for meth in ("direct", "rigorous"):
                    sd = sch[meth]
                    cells = []
                    for n in chunk:
                        v = sd.get(n)
                        cells.append(f"{'-':>8}" if v is None else f"{v * _unit_scale(n, unit):>8.2f}")
                    lines.append(f"  {sch['rows']:>4} {sch['pairs']:<10} {sch['control']:<9} "
                                 f"{meth:<8}" + "".join(cells))
    return "\n".join(lines) + "\n"


# --- predict polynomial and predict resection ------------------------------------------------

CELL = 8  # width of a number in the matrices
ZERO = 1e-12  # |value| below this is written 0 (the zeros of a symmetric layout)


def _cell(v: float, digits: int = 3) -> str:
    return f"{'0':>{CELL}}" if abs(v) < ZERO else f"{v + 0.0:>{CELL}.{digits}f}"


Rows = Sequence[Sequence[float]] | np.ndarray


def matrix(rows: Sequence[str], cols: Sequence[str], M: Rows, lead: int = 6, indent: str = "",
           extra: Sequence[tuple[str, Sequence[float] | np.ndarray]] = ()) -> list[str]:
    """A labelled matrix (exact zeros as 0), the columns in blocks that fit :data:`WIDTH`;
    ``extra`` rows (a sum) follow the rows of each block."""
    per = max(1, (WIDTH - len(indent) - lead) // CELL)
    out: list[str] = []
    for start in range(0, max(len(cols), 1), per):
        sl = slice(start, start + per)
        if start:
            out.append("")
        out.append(indent + " " * lead + "".join(f"{c:>{CELL}}" for c in cols[sl]))
        for name, row in [*zip(rows, M), *extra]:
            out.append(f"{indent}{name:<{lead}}" + "".join(_cell(v) for v in list(row)[sl]))
    return out


def render_polynomial(rep: dict[str, Any]) -> str:
    """The printed summary of ``postcal predict polynomial``: Q_xi and D_v, the diagonal of K_V
    (11) per point, G_u_xi (25) with its sums and the residual share, and (26) at each point
    asked for."""
    terms, unm = rep["terms"], rep["unmodelled"]
    degree = max(sum(parse_term(t)) for t in terms)
    lines = [f"[[Polynomial]] degree {degree}, {len(terms)} terms; coordinates normalised by "
             f"c = {rep['c']:.6g}", "[[Q_xi]] (cofactors of the terms, unit weight 1)"]
    lines += matrix(terms, terms, rep["Q"])
    lines.append(f"D_v = sum of Q_xi = {rep['Dv']:.4f} s^2 (dispersion of the residual deviation at "
                 "x = y = c)")
    K = np.asarray(rep["K_V"])
    pts = rep["points"]
    lines += ["", "[[K_V]] (11) = A_xi Q_xi A_xi^T, unit weight 1: the diagonal, the dispersion "
                  "of the fitted", "  polynomial at each point; 1 - K_V is the share left to its "
                  "residual (the full matrix: --json)",
              f"  {'id':<10}{'xi':>8}{'eta':>8}{'K_V':>8}{'1 - K_V':>9}"]
    for i, (pid, xi, eta) in enumerate(zip(pts["id"], pts["xi"], pts["eta"])):
        lines.append(f"  {str(pid)[:10]:<10}{xi:>8.3f}{eta:>8.3f}{K[i, i]:>8.3f}{1 - K[i, i]:>9.3f}")
    if unm:
        G = np.asarray(rep["G"])
        rms = np.sqrt((np.asarray(rep["residual_share"]) ** 2).mean(axis=0))
        lines += ["", "[[G_u_xi]] (share of each unmodelled term absorbed by each term)"]
        lines += matrix(terms, unm, G, extra=[("sum", G.sum(axis=0)), ("rms v", rms)])
        lines.append("  (rms v: the residual share A_p - A G at the points, RMS)")
    for a in rep.get("at", []):
        lines += ["", f"[[At xi = {a['xi']:.4g}, eta = {a['eta']:.4g}]] (x = {a['x']:.4g}, "
                      f"y = {a['y']:.4g} in the unit of the points)",
                  f"  D = a Q_xi a^T = {a['D']:.4f} s^2 (dispersion of the fitted polynomial here)"]
        if unm:
            lines.append("  (26) G_u_xi xi^k eta^l: share of each unmodelled term absorbed here "
                         "(unit: its value at x = y = c)")
            lines += matrix(terms, unm, [[a["G"][t][u] for u in unm] for t in terms], indent="  ",
                            extra=[("sum", [a["absorbed"][u] for u in unm]),
                                   ("left", [a["residual"][u] for u in unm])])
    return "\n".join(lines)


def render_resection(rep: dict[str, Any], angle_unit: str = "mgon") -> str:
    """The printed summary of ``postcal predict resection``: sd in mm and the display unit, the
    correlation matrix (|r| < 1e-9 written 0), the closed form check, Q_xi (14) and, with
    unmodelled terms, G_xi_x and G_xi_y (25) in the paper's layout and (26) at each point asked
    for.  The covariance itself, in mixed SI units (m, rad), is in the JSON document."""
    k = ANGLE_UNITS[angle_unit]
    K = np.asarray(rep["covariance"])
    sd = np.sqrt(np.diag(K))
    shown = [(1000 * v, "mm") if i < 3 else (k * v, angle_unit) for i, v in enumerate(sd)]
    lines = [f"[[Resection]] {rep['n_points']} points, f = {rep['focal_length']:g} mm, H = "
             f"{rep['height']:g} m, image sd {rep['image_sd'] * 1000:.1f} um", "  a priori sd:"]
    for part in (slice(0, 3), slice(3, 6)):
        lines.append("    " + ", ".join(f"{n} {v:.3g} {u}"
                                        for n, (v, u) in zip(EO_NAMES[part], shown[part])))
    C = K / np.outer(sd, sd)
    C[np.abs(C) < 1e-9] = 0.0
    lines.append("  correlations (dimensionless; the covariance in m and rad: --json):")
    lines.append(f"  {'':<7}" + "".join(f"{n:>8}" for n in EO_NAMES))
    for n, row in zip(EO_NAMES, C):
        lines.append(f"  {n:<7}" + "".join(f"{v + 0.0:>8.3f}" for v in row))
    diff = rep["closed_form_difference"]
    if diff is not None:
        lines.append(f"  closed form (13)-(15): {'agrees' if diff < 1e-9 else 'DISAGREES'} with the "
                     f"numerical inverse (largest relative difference {diff:.2g})")
    else:
        lines.append("  closed form (13)-(15): not applicable (the layout is not symmetric about "
                     "both axes)")
    Qx = np.asarray(rep["Q_xi"])
    Qx = np.where(np.abs(Qx) < 1e-12 * np.abs(Qx).max(), 0.0, Qx)
    lines += ["", f"[[Q_xi]] (14): normalised cofactors, c = {rep['c']:g} mm; K_u(i, j) = s^2 "
                  "Q_xi(i, j) L_i L_j", "  with L = H/f, H/f, H/c, f/c^2, f/c^2, 1/c for Xs .. kappa"]
    lines += matrix(EO_NAMES, EO_NAMES, Qx, lead=8, indent="  ")
    lk = rep.get("leakage")
    if lk:
        terms = lk["terms"]
        for axis in ("x", "y"):
            lines += ["", f"[[G_xi_{axis}]] (25): share of a systematic error in {axis} (each term "
                          "in units of its value at x = y = c)", "  absorbed by each element "
                          "(normalised, docs/method.md section 11)"]
            lines += matrix(EO_NAMES, terms, [[lk[axis][e][t] for t in terms] for e in EO_NAMES],
                            lead=8, indent="  ", extra=[("sum", [lk["sums"][axis][t] for t in terms])])
        for a in rep.get("at", []):
            lines += ["", f"[[At xi = {a['xi']:.4g}, eta = {a['eta']:.4g}]] (x = {a['x']:.4g} mm, "
                          f"y = {a['y']:.4g} mm)", "  (26): the image displacement each element "
                          "absorbs here, per unit of the error at x = y = c"]
            for axis in ("x", "y"):
                d = a[f"errors_in_{axis}"][f"d{axis}"]
                M = [[d[e][t] for t in terms] for e in EO_NAMES]
                lines.append(f"  errors in {axis}, absorbed in d{axis} (the other coordinate: --json)")
                lines += matrix(EO_NAMES, terms, M, lead=8, indent="  ",
                                extra=[("sum", np.sum(M, axis=0))])
    return "\n".join(lines)
