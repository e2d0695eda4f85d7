"""The printed summary of ``postcal predict block``, rendered from its JSON mapping alone:
the a priori sd of each parameter, the leakage of unmodelled effects and the planned schemes
(the conventions of :mod:`postcal.report.text`).
"""

from __future__ import annotations

from typing import Any

from ..core.parameters import RO_NAMES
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
