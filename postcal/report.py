"""The human report, rendered from the JSON report mapping alone (angles rad -> display unit)."""

from __future__ import annotations

from typing import Any

from .config import ANGLE_UNITS
from .parameters import RO_NAMES

CORRELATION_SHOWN = 0.5


def _scale(unit: str, angle_unit: str) -> tuple[float, str]:
    return (ANGLE_UNITS[angle_unit], angle_unit) if unit == "rad" else (1.0, unit)


def _num(v: float | None, width: int = 10, digits: int = 3) -> str:
    return f"{'-':>{width}}" if v is None else f"{v:>{width}.{digits}f}"


def _xyz(d: dict[str, float]) -> str:
    return "  ".join(f"{k} {1000 * v:8.1f}" for k, v in d.items())


def render_parameters(params: dict[str, dict], angle_unit: str) -> list[str]:
    """[[Parameters]]: value, sd, t and status of every parameter, with why a number is missing."""
    lines = [f"  {'name':<8}{'value':>11}{'sd':>10}{'t':>8}  unit    status  (* significant)"]
    for name, p in params.items():
        k, unit = _scale(p["unit"], angle_unit)
        val = None if p["value"] is None else p["value"] * k
        sd = None if p["sigma"] is None else p["sigma"] * k
        t = p.get("t")
        note = f"  ({p['note']})" if p.get("note") else ""
        star = "*" if p.get("significant") else " "
        lines.append(f"  {name:<8}{_num(val, 11)}{_num(sd)}{_num(t, 8, 1)}{star} {unit:<7} "
                     f"{p['status']}{note}")
    return lines


def render_correlations(corr: dict[str, Any]) -> list[str]:
    names, C = corr["names"], corr["matrix"]
    pairs = [(names[i], names[j], C[i][j]) for i in range(len(names))
             for j in range(i + 1, len(names)) if abs(C[i][j]) > CORRELATION_SHOWN]
    if not pairs:
        return [f"  none above {CORRELATION_SHOWN}"]
    pairs.sort(key=lambda x: -abs(x[2]))
    return [f"  C({a}, {b}) = {c:+.3f}" for a, b, c in pairs]


def render_solution(label: str, sol: dict[str, Any], angle_unit: str) -> str:
    """A solution's statistics, parameters and correlations."""
    s0 = sol["sigma0"]
    lines = [f"[[Statistics]] {label}",
             f"  tie pairs {sol['tie_pairs']}, observations {sol['observations']}, "
             f"degrees of freedom {sol['dof']}",
             f"  sigma0 a posteriori {'-' if s0 is None else f'{s0:.4g}'} (unit weight; the a priori "
             "sd of DX, DY, DZ have weight 1)",
             f"  discrepancy RMS before (mm)  {_xyz(sol['rms_before'])}",
             f"  discrepancy RMS after  (mm)  {_xyz(sol['rms_after'])}"]
    g = sol.get("global_test")
    if g is not None and g.get("applicable") is False:
        lines.append(f"  global test: not applicable ({g['reason']})")
    elif g is not None:
        verdict = "passed" if g["passed"] else "FAILED"
        lines.append(f"  global test: chi2 = {g['statistic']:.1f} with {g['dof']} dof, p = "
                     f"{g['p_value']:.3g}: {verdict} at alpha = {g['alpha']} (sigma0 against the "
                     "a priori sd)")
    if sol.get("message"):
        lines.append(f"  no estimate: {sol['message']}")
    if "estimability" in sol:
        e = sol["estimability"]
        lines.append(f"  estimability: rank {e['rank']}; smallest relative singular value "
                     f"{e['relative_singular_values'][0]:.3g}")
    lines += ["[[Parameters]]"] + render_parameters(sol["parameters"], angle_unit)
    lines += [f"[[Correlations]] (above {CORRELATION_SHOWN})"] + render_correlations(
        sol["correlations"])
    return "\n".join(lines)


def _strip_table(report: dict[str, Any], angle_unit: str) -> list[str]:
    names = [n for n, p in report["block"]["parameters"].items() if p["status"] == "estimated"]
    for sol in report["strips"].values():
        names += [n for n, p in sol["parameters"].items()
                  if p["status"] == "estimated" and n not in names]
    head = f"  {'strip':<8}{'pairs':>6}{'sigma0':>9}" + "".join(f"{n:>16}" for n in names)
    lines = [head]
    for sid, sol in report["strips"].items():
        s0 = "-" if sol["sigma0"] is None else f"{sol['sigma0']:.3g}"
        cells = []
        for n in names:
            p = sol["parameters"].get(n)
            if p is None or p["value"] is None:
                cells.append(f"{'-':>16}")
                continue
            k, _ = _scale(p["unit"], angle_unit)
            sd = "" if p["sigma"] is None else f"({p['sigma'] * k:.2f})"
            cells.append(f"{p['value'] * k:>9.2f}{sd:<7}")
        lines.append(f"  {sid:<8}{sol['tie_pairs']:>6}{s0:>9}" + "".join(cells))
    return lines


def _congruency(c: dict[str, Any] | None) -> list[str]:
    if c is None:
        return ["  one strip: nothing to compare"]
    o = c["overall"]
    if o["F"] is None:
        lines = [f"  overall: not testable (df {o['df1']}, {o['df2']})"]
    else:
        verdict = "congruent" if o["congruent"] else "NOT congruent"
        lines = [f"  common set {', '.join(c['parameters'])}",
                 f"  overall F({o['df1']}, {o['df2']}) = {o['F']:.3f}, p = {o['p_value']:.3g}: "
                 f"{verdict} at alpha = {o['alpha']}"]
    for sid, t in c["strips"].items():
        if t["F"] is not None:
            verdict = "congruent" if t["congruent"] else "NOT congruent"
            lines.append(f"  strip {sid} vs the rest: F({t['df1']}, {t['df2']}) = {t['F']:.3f}, "
                         f"p = {t['p_value']:.3g}: {verdict}")
    if c["rejected"]:
        fin = c["final"]
        lines.append(f"  rejected, least congruent first: {', '.join(c['rejected'])}; the rest: "
                     f"F({fin['df1']}, {fin['df2']}) = {fin['F']:.3f}, p = {fin['p_value']:.3g}")
    for sid, why in c["excluded"].items():
        lines.append(f"  strip {sid} not tested: {why}")
    lines.append(f"  block-wide from strips {', '.join(c['strips_used'])}")
    return lines


def render_text(report: dict[str, Any]) -> str:
    """The printed summary of a solve report."""
    unit = report["config"]["display"]["angle_unit"]
    c, p = report["counts"], report["p_field"]
    pairs = report["config"]["estimation"]["pairs"]
    lines = [f"postcal solve ({report['method']} method): {report['source']}"]
    lines += [f"  {n}" for n in report.get("notes", [])]
    lines += ["", "[[Input]]",
             f"  {c['rows']} rows: {c['strips']} strips, {c['models']} models, {c['points']} points "
             f"({c['tie']} tie, {c['control']} control, {c['check']} check, {c['pc']} pc rows)",
             f"  tie pairs: {c['pairs_same_strip']} same-strip, {c['pairs_cross_strip']} cross-strip "
             f"(block-wide uses: {pairs}); {c['pc_pairs']} projection-centre pairs carry no "
             "deformation and are not used",
             f"  model points seen in one model only: {c['points_in_one_model']} (kept, not used)",
             f"  p field: x_n = {p['x_node']:.2f} mm, rows at y = "
             + ", ".join(f"{y:+.2f}" for y in p["y_nodes"]) + " mm",
             "", f"[[Strips]] (same-strip pairs; angles in {unit}, p in um; value(sd))"]
    lines += _strip_table(report, unit)
    lines += ["", "[[Congruency]]"] + _congruency(report["congruency"])
    lines += ["", render_solution("block", report["block"], unit)]
    vc = (report.get("variance_components") or {}).get("block")
    if vc:
        lines.append(f"[[Variance components]] sd of a model coordinate X, Y {1000 * vc['sd_xy_m']:.1f} mm "
                     f"({vc['xy']:.3f} x a priori), Z {1000 * vc['sd_z_m']:.1f} mm "
                     f"({vc['z']:.3f} x a priori); the block solution is weighted with them")
    corr = report["correction"]
    lines += ["", f"[[Correction]] with the {corr['parameters']} parameters; largest |change| (mm): "
              + _xyz(corr["max_abs"])]
    lines += ["", "[[Blunders]] (data snooping of the tie pairs)"] + _blunders(report)
    if "adjustment" in report:
        lines += ["", "[[Adjustment]] independent models, before and after the correction"]
        lines += _before_after(report["adjustment"])
    if report["warnings"]:
        lines += ["", "[[Warnings]]"] + [f"  {w}" for w in report["warnings"]]
    return "\n".join(lines) + "\n"


def render_adjustment(rep: dict[str, Any]) -> str:
    """The printed summary of an independent-model adjustment."""
    c = rep["counts"]
    s0 = rep["sigma0"]
    lines = ["[[Adjustment]] independent models, 7 parameters each",
             f"  {rep['source']}: {c['models']} models, {c['points']} points, {c['rows']} model "
             f"points used; control {c['control_points']}, check {c['check_points']}",
             f"  datum: {rep['datum']}" + ("" if rep["datum"] == "control" else
                                          " (first model held fixed; control not used)"),
             f"  iterations {rep['iterations']}" + ("" if rep["converged"] else " (NOT converged)"),
             f"  sigma0 a posteriori {'-' if s0 is None else f'{s0:.4g}'}, degrees of freedom "
             f"{rep['dof']}"]
    if rep.get("residual_rms"):
        lines.append(f"  model-coordinate residual RMS (mm)  {_xyz(rep['residual_rms'])}")
    chk = rep["check_points"]
    if chk["rmse"]:
        lines.append(f"  check-point RMSE (mm) over {chk['count']}  {_xyz(chk['rmse'])}")
    else:
        lines.append("  check-point RMSE: no check points with reference coordinates")
    return "\n".join(lines)


def _before_after(adj: dict[str, Any]) -> list[str]:
    b, a = adj["before"], adj["after"]
    lines = [f"  datum: {b['datum']}" + ("" if b["datum"] == "control" else
                                         " (first model held fixed; no usable control)"),
             f"  {'':<28}{'before':>22}{'after':>22}"]

    def s0(x):
        return "-" if x["sigma0"] is None else f"{x['sigma0']:.4g}"

    lines.append(f"  {'sigma0':<28}{s0(b):>22}{s0(a):>22}")
    for label, key in (("residual RMS (mm)", "residual_rms"),):
        if b.get(key) and a.get(key):
            for k in "xyz":
                lines.append(f"  {label + ' ' + k:<28}{1000 * b[key][k]:>22.1f}"
                             f"{1000 * a[key][k]:>22.1f}")
    cb, ca = b["check_points"]["rmse"], a["check_points"]["rmse"]
    if cb and ca:
        for k in "xyz":
            lines.append(f"  {'check-point RMSE (mm) ' + k:<28}{1000 * cb[k]:>22.1f}"
                         f"{1000 * ca[k]:>22.1f}")
        lines.append(f"  over {a['check_points']['count']} check points")
    else:
        lines.append("  check-point RMSE: no check points with reference coordinates")
    return lines


def _blunders(report: dict[str, Any]) -> list[str]:
    snoop = report["config"]["estimation"].get("snooping", True)
    robust = report["config"]["estimation"].get("robust", "none")
    if not snoop and robust == "none":
        return ["  off (estimation.snooping: false)"]
    found = report.get("blunders") or []
    lines = [f"  {len(found)} tie pair(s) rejected" + (":" if found else "")]
    if report["method"] == "rigorous":
        lines.insert(0, "  screened on the tie-pair discrepancies; both model points of a rejected "
                        "pair left the adjustment")
    for b in found[:20]:
        res = "  ".join(f"{k} {1000 * v:8.1f}" for k, v in zip("xyz", b["residual"]))
        lines.append(f"  point {b['point']} in {b['models'][0]} / {b['models'][1]}: |w| = "
                     f"{b['normalised_residual']:.1f}, residual (mm) {res}  ({b['found_in']})")
    if len(found) > 20:
        lines.append(f"  ... and {len(found) - 20} more (see the JSON report)")
    rel = report.get("reliability")
    if rel:
        m = rel["mdb_m"]
        lines.append(f"  reliability: redundancy mean {rel['redundancy']['mean']:.2f} (min "
                     f"{rel['redundancy']['min']:.2f}); minimal detectable blunder, median (mm): "
                     + "  ".join(f"{k} {1000 * m[k]['median']:.0f}" for k in "xyz")
                     + f"; {rel['undetectable']} pair(s) where a blunder is undetectable")
    return lines


def _unit_scale(name: str, angle_unit: str) -> float:
    return _scale("rad" if name in RO_NAMES else "um", angle_unit)[0]


def render_prediction(rep: dict[str, Any]) -> str:
    """The printed summary of ``postcal predict block``."""
    unit = rep["config"]["display"]["angle_unit"]
    lines = [f"postcal predict block: {rep['source']}",
             "a priori sd from the sd of a model coordinate (model.sd_xy, sd_z; a "
             "discrepancy has sqrt(2) times it)"]
    for key in ("direct", "rigorous"):
        m = rep.get(key)
        if not m:
            continue
        lines += ["", f"[[{key.capitalize()} method]]",
                  f"  {'name':<8}{'sd':>12}  unit"]
        for n, sd in m["sd"].items():
            k, u = _scale("rad" if n in RO_NAMES else "um", unit)
            lines.append(f"  {n:<8}{_num(None if sd is None else sd * k, 12, 4)}  {u}"
                         + ("" if sd is not None else "  not estimable"))
        lines.append(f"  not determined separately: {', '.join(m['not_estimable']) or 'none'}")
        lines.append("  leakage of unmodelled effects into the estimates (per unit of the effect):")
        for eff, g in m["leakage"].items():
            cells = ", ".join(f"{n} {v * _unit_scale(n, unit):+.3g}" for n, v in g.items()
                              if abs(v) > 1e-12)
            lines.append(f"    {eff}: {cells or 'none'}")
        worst = [(abs(v), t, n) for t, g in m.get("wrong_y_convention", {}).items()
                 for n, v in g.items() if (t in RO_NAMES) == (n in RO_NAMES)]
        if worst:
            v, t, n = max(worst)
            lines.append(f"    model formed with the other Y convention: largest leakage {v:.3g} of "
                         f"the true {t} into {n} (full matrix in the JSON report)")
    if rep.get("schemes"):
        lines += ["", f"[[Schemes]] a priori sd (angles {unit}, p um) of the planned block"]
        names = list(rep["schemes"][0]["direct"])
        lines.append(f"  {'rows':>4} {'pairs':<10} {'control':<9} {'method':<8}"
                     + "".join(f"{n:>9}" for n in names[:9]))
        for s in rep["schemes"]:
            for meth in ("direct", "rigorous"):
                sd = s[meth]
                cells = []
                for n in names[:9]:
                    v = sd.get(n)
                    k = _unit_scale(n, unit)
                    cells.append(f"{'-':>9}" if v is None else f"{v * k:>9.3f}")
                lines.append(f"  {s['rows']:>4} {s['pairs']:<10} {s['control']:<9} {meth:<8}"
                             + "".join(cells))
    return "\n".join(lines) + "\n"
