"""The human report, rendered from the typed records of a report
(:class:`~postcal.results.report.SolveReport`, :class:`~postcal.results.report.AdjustmentReport`:
of a result, or of a saved report.json read by their one reader ``from_dict``; angles rad ->
display unit).

Conventions (docs/cli.md): every line at most :data:`WIDTH` characters; a value with its sd is
written with the decimals of the sd at two significant digits (``19.10(0.11)``); sigma0 and
other ratios with three decimals; lengths on screen in mm with one decimal.  Blocks of more
than :data:`COMPACT_STRIPS` strips get a compact summary (block result, the strips that fail a
test, the worst blunders, counts) unless ``full`` is asked for.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from ..core.block import listing
from ..core.parameters import RO_NAMES
from ..errors import reword
from ..results.adjust_result import AdjustResult
from ..results.control import ControlTests
from ..results.records import ParameterResult, SolutionRecord, Status
from ..results.report import AdjustmentReport, SolveReport
from ..results.solve_result import SolveResult
from .congruency import congruency_lines
from .lines import (
    COMPACT_STRIPS,
    CORRELATION_SHOWN,
    SHOWN_BLUNDERS,
    SHOWN_IDS,
    SHOWN_STRIPS,
    WIDTH,
    decimals,
    display_scale,
    id_list,
    in_brackets,
    pack,
    plural,
    ratio,
    value_sd,
    wrap,
    xyz_mm,
)

__all__ = ["COMPACT_STRIPS", "SHOWN_IDS", "WIDTH", "decimals", "display_scale", "id_list",
           "pack", "plural", "ratio", "render_adjustment", "render_text", "summary",
           "value_sd", "wrap"]

COMBINED_LEGEND = ("combined: the value estimates the combination its note names, not the "
                   "parameter alone (the parameters it absorbs are held at 0)")


def reading(p: ParameterResult, plain: Callable[[str], str] = str) -> str:
    """The note of a parameter as the HTML page prints it (``plain`` applied to the note's own
    text): for a combination what its value estimates in named terms (:func:`estimand_line`,
    in place of the note of how much of each base parameter held at 0 it absorbs), then the
    rest."""
    if not p.estimand:  # a combination (combined, or derived from combined ones)
        return plain(p.note)
    return "; ".join([estimand_line(p)] + [plain(part) for part in _own_note(p)])


def estimand_line(p: ParameterResult) -> str:
    """'estimates phi2 + 0.57 mgon/um x (pa1 + pa3), not phi2 alone: pa1, pa3 are held at 0'."""
    held = p.absorbs
    return (f"estimates {p.estimand}, not {p.name} alone: {', '.join(held)} "
            f"{'is' if len(held) == 1 else 'are'} held at 0")


def _own_note(p: ParameterResult) -> list[str]:
    """The parts of a combination's note besides how much it absorbs (a tie, a weak
    determination)."""
    return [part for part in p.note.split("; ") if part and not part.startswith("absorbs the base")]


def render_parameters(params: tuple[ParameterResult, ...], angle_unit: str) -> list[str]:
    """[[Parameters]]: value, sd, t and status of every parameter, with why a number is missing
    and, for a combination, what its value estimates.

    Value and sd have the decimals of the sd (two significant digits); t one decimal.
    """
    lines = [f"  {'name':<8}{'value':>11}{'sd':>10}{'t':>8}  {'unit':<6}status  (* significant)"]
    for p in params:
        k, unit = display_scale(p.unit, angle_unit)
        val = None if p.value is None else p.value * k
        sd = None if p.sigma is None else p.sigma * k
        d = decimals(sd)
        t = p.t_value
        star = "*" if p.significant else " "
        sval = "-" if val is None else f"{val:.{d}f}"
        ssd = "-" if sd is None else f"{sd:.{d}f}"
        st = "-" if t is None else f"{t:.1f}"
        first = f"  {p.name:<8}{sval:>11}{ssd:>10}{st:>8}{star} {unit:<6}{p.status.value}"
        combined = bool(p.estimand)  # combined, or derived from combined estimates
        note = "; ".join(in_brackets(t) for t in _own_note(p)) if combined else in_brackets(p.note)
        if note and not combined and len(first) + 3 + len(note) <= WIDTH:
            lines.append(f"{first} ({note})")
            continue
        lines.append(first)
        if combined:  # what the value estimates, on a line of its own (it has parentheses)
            lines += wrap(estimand_line(p), " " * 12, " " * 12)
        if note:
            lines += wrap(f"({note})", " " * 12, " " * 12)
    return lines


def render_correlations(corr: dict[str, Any]) -> list[str]:
    names, C = corr["names"], corr["matrix"]
    pairs = [(names[i], names[j], C[i][j]) for i in range(len(names))
             for j in range(i + 1, len(names)) if abs(C[i][j]) > CORRELATION_SHOWN]
    if not pairs:
        return [f"  none above {CORRELATION_SHOWN}"]
    pairs.sort(key=lambda x: -abs(x[2]))
    return pack([f"C({a}, {b}) {c:+.2f}" for a, b, c in pairs])


def render_solution(label: str, rec: SolutionRecord, angle_unit: str) -> str:
    """A solution's statistics, parameters and correlations."""
    lines = [f"[[Statistics]] {label}",
             f"  tie pairs {rec.tie_pairs}, observations {rec.observations}, "
             f"degrees of freedom {rec.dof}",
             f"  sigma0 a posteriori {ratio(rec.sigma0)} (unit weight: the a priori sd of DX, "
             "DY, DZ have weight 1)",
             f"  discrepancy RMS before (mm)  {xyz_mm(rec.rms_before)}",
             f"  discrepancy RMS after  (mm)  {xyz_mm(rec.rms_after)}"]
    if rec.global_test is not None:
        lines += wrap(rec.global_test.summary())
    if rec.message:
        lines += wrap(f"no estimate: {rec.message}")
    if rec.estimability is not None:
        e = rec.estimability
        lines.append(f"  estimability: rank {e['rank']}; smallest relative singular value "
                     f"{e['relative_singular_values'][0]:.2g}")
    lines += ["[[Parameters]]"] + render_parameters(rec.parameters, angle_unit)
    lines += [f"[[Correlations]] above {CORRELATION_SHOWN}"] + render_correlations(
        dict(rec.correlations))
    return "\n".join(lines)


def as_report(report: SolveReport | Mapping[str, Any]) -> SolveReport:
    """The typed report (a mapping, report.json, read by :meth:`SolveReport.from_dict`)."""
    return report if isinstance(report, SolveReport) else SolveReport.from_dict(report)


def strip_flags(report: SolveReport | Mapping[str, Any]) -> dict[str, str]:
    """The strips that fail a test, worst first, with what failed.

    A strip fails when the congruency test rejected it or found it not congruent with the rest,
    or when its global test failed; congruency failures come first, then by how far sigma0 is
    from the a priori sd.

    Parameters
    ----------
    report : SolveReport or mapping
        A solve report.

    Returns
    -------
    dict
        Strip id -> reason, ordered worst first.
    """
    rep = as_report(report)
    c = rep.congruency
    rejected = list(c.rejected) if c is not None else []
    bad: list[tuple[tuple[int, float], str, str]] = []
    for sid, sol in rep.strips.items():
        why, key = [], (2, 0.0)
        t = c.per_strip.get(sid) if c is not None else None
        if sid in rejected:
            why.append("F: rejected by the congruency test")
            key = (0, float(rejected.index(sid)))
        elif t is not None and t.F is not None and t.passed is False:
            why.append(f"F: not congruent, p = {t.p_value:.2g}")
            key = (1, t.p_value if t.p_value is not None else 0.0)
        g = sol.global_test
        if g is not None and g.failed:
            why.append(f"chi2: global test failed, p = {g.p_value:.2g}")
            if key[0] == 2:
                key = (2, -abs(math.log(max(g.sigma0_ratio or sol.sigma0 or 1, 1e-9))))
        if why:
            bad.append((key, sid, "; ".join(why)))
    bad.sort(key=lambda x: x[0])
    return {sid: why for _, sid, why in bad}


def strip_table(report: SolveReport | Mapping[str, Any], angle_unit: str,
                strips: list[str] | None = None, flags: dict[str, str] | None = None) -> list[str]:
    """Strip, pairs, sigma0, test flag and the parameters as value(sd), split into blocks of
    columns that fit :data:`WIDTH` (angles, then p terms)."""
    rep = as_report(report)
    sel = list(rep.strips) if strips is None else strips
    sols = {sid: rep.strips[sid] for sid in sel}
    names = rep.block.unknowns
    for sid in sel:
        names += [n for n in sols[sid].unknowns if n not in names]
    if not sel:
        return ["  none"]
    idw = max(5, *(len(str(s)) for s in sel)) + 1
    cell = 14
    per_line = max(1, (WIDTH - 2 - idw - 6 - 8 - 7) // cell)
    groups = [[n for n in names if n in RO_NAMES], [n for n in names if n not in RO_NAMES]]
    chunks = [g[i:i + per_line] for g in groups for i in range(0, len(g), per_line) if g]
    flags = flags or {}
    lines = []
    combined = False
    for ci, chunk in enumerate(chunks):
        if ci:
            lines.append("")
        lines.append(f"  {'strip':<{idw}}{'pairs':>6}{'sigma0':>8}{'fails':>7}"
                     + "".join(f"{n:>{cell}}" for n in chunk))
        for sid in sel:
            sol = sols[sid]
            cells = []
            for n in chunk:
                p = sol.parameter(n)
                if p is None or p.value is None:
                    cells.append(f"{'-':>{cell}}")
                    continue
                k, _ = display_scale(p.unit, angle_unit)
                txt = value_sd(p.value * k, None if p.sigma is None else p.sigma * k)
                combined |= p.status is Status.COMBINED
                if p.status is Status.COMBINED:
                    txt = "~" + txt
                cells.append(f"{txt:>{cell}}")
            flag = ",".join(w.split(":")[0] for w in flags[sid].split("; ")) if sid in flags else "ok"
            lines.append(f"  {str(sid):<{idw}}{sol.tie_pairs:>6}{ratio(sol.sigma0):>8}"
                         f"{flag:>7}" + "".join(cells))
    if combined:
        lines += wrap("~ combined: the value absorbs parameters held at 0; what a strip's value "
                      "estimates is its estimand in report.json (strips.<strip>.parameters), "
                      "which can differ from the block's")
    return lines


def summary(result: SolveResult | AdjustResult, full: bool | None = None,
            words: Mapping[str, str] | None = None) -> str:
    """The printed summary of a result: of a solve (``full`` and ``words`` as for
    :func:`render_text`), or of an adjustment (:func:`render_adjustment`)."""
    if isinstance(result, AdjustResult):
        return render_adjustment(AdjustmentReport.from_dict(result.to_dict()))
    return render_text(SolveReport.from_dict(result.to_dict(words=words)), full, words)


def render_text(report: SolveReport | Mapping[str, Any], full: bool | None = None,
                words: Mapping[str, str] | None = None, corrected_file: str | None = None,
                solver: bool = False) -> str:
    """The printed summary of a solve report.

    Parameters
    ----------
    report : SolveReport or mapping
        The report of ``postcal solve`` (a mapping: report.json, read by
        :meth:`SolveReport.from_dict`).
    full : bool or None
        True: every table in full; False: compact; None: compact above
        :data:`COMPACT_STRIPS` strips.
    words : mapping or None
        How the summary names settings (:func:`postcal.errors.reword`; None: the library's
        words, the command line gives its flags).

    corrected_file : str or None
        The corrected file written (``-o``), which flags the rows left uncorrected; None: none
        is written, and none is named.
    solver : bool
        Also the line of how the model systems were solved (library, ordering,
        factorisations): the HTML page's full summary, the command line with ``-v``.

    Returns
    -------
    str
        Lines of at most :data:`WIDTH` characters.
    """
    rep = as_report(report)
    unit = rep.angle_unit
    c = rep.counts
    n_strips = len(rep.strips)
    if full is None:
        full = n_strips <= COMPACT_STRIPS
    pairs = rep.estimation["pairs"]
    lines = [f"postcal solve, {rep.method} method: {rep.source}"]
    for note in rep.notes:
        lines += wrap(note)
    lines += ["", "[[Input]]"]
    lines += wrap(f"{c.rows} rows: {plural(c.strips, 'strip')}, {plural(c.models, 'model')}, "
                  f"{plural(c.points, 'point')}; rows by kind: {c.tie} tie, {c.control} "
                  f"control, {c.check} check, {c.pc} projection centre")
    lines += wrap(f"tie pairs: {c.pairs_same_strip} same-strip, {c.pairs_cross_strip} "
                  f"cross-strip, block-wide uses {pairs}; {c.pc_pairs} projection-centre pairs "
                  "carry no deformation and are not used")
    lines.append(f"  model points seen in one model only: {c.points_in_one_model} (kept, not used)")
    lines += wrap(f"p field: x_n = {rep.x_node:.2f} mm, rows at y = "
                  + ", ".join(f"{y:+.2f}" for y in rep.y_nodes) + " mm")
    flags = strip_flags(rep)
    head = f"[[Strips]] same-strip pairs; angles in {unit}, p in um; value(sd)"
    if full:
        lines += ["", head] + strip_table(rep, unit, None, flags)
        if flags:
            lines.append("  fails: F the congruency test, chi2 the strip's global test")
    else:
        shown = list(flags)[:SHOWN_STRIPS]
        lines += ["", head + "; only strips that fail a test"]
        n_f = sum("F:" in w for w in flags.values())
        n_g = sum("chi2:" in w for w in flags.values())
        lines += wrap(f"{len(flags)} of {plural(n_strips, 'strip')} fail a test ({n_f} the congruency "
                      f"F test, {n_g} their global chi2 test)"
                      + (f", the worst {len(shown)} shown" if len(shown) < len(flags) else "")
                      + reword("; every strip: {every_strip}", words))
        if shown:
            lines += strip_table(rep, unit, shown, flags)
    lines += ["", "[[Congruency]]"] + congruency_lines(rep.congruency, n_strips, full,
                                                  str(rep.estimation.get("block_from", "")))
    lines += ["", render_solution("block", rep.block, unit)]
    vc = (rep.variance_components or {}).get("block")
    if vc:
        lines += wrap(vc.summary(), "")
    lines += ["", f"[[Correction]] with the {rep.correct_with} parameters; largest |change| (mm): "
              + xyz_mm(rep.max_correction)]
    if left := uncorrected(rep):
        lines += wrap(left + (f"; {corrected_file} flags them in its column correction_flag"
                              if corrected_file else ""))
    lines += ["", "[[Blunders]] data snooping of the tie pairs"] + _blunders(rep, full)
    lines += control_lines(rep.control_tests)
    if rep.unconverged:
        lines += ["", reword("[[Convergence]] NOT converged: written on request ({unconverged})",
                             words)]
        for u in rep.unconverged:
            lines += wrap(u)
    if rep.before is not None and rep.after is not None:
        lines += ["", "[[Adjustment]] independent models, before and after the correction"]
        lines += _before_after(rep.before, rep.after)
        if solver and rep.solver is not None:
            lines += wrap(rep.solver.summary())
    if rep.warnings:
        lines += ["", "[[Warnings]]"]
        for w in (rep.warnings if full else grouped_warnings(list(rep.warnings))):
            lines += wrap(w)
    return "\n".join(lines) + "\n"


def uncorrected(report: SolveReport | Mapping[str, Any]) -> str:
    """'N rows left uncorrected: blunder a, outside model b', or '' where none are."""
    counts = as_report(report).uncorrected_rows
    total = sum(counts.values())
    if not total:
        return ""
    parts = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in counts.items() if v)
    return f"{plural(total, 'row')} cannot be corrected: {parts}"


def grouped_warnings(warnings: list[str], at_least: int = 4) -> list[str]:
    """Warnings that differ only in a strip id and numbers, collapsed into one line when there
    are ``at_least`` of them (the compact summary; the full one and the report list each)."""
    import re

    def key(w: str) -> str:
        return re.sub(r"[-+]?\d[\d.e+-]*", "#", re.sub(r"\bstrip \S+", "strip *", w))

    groups: dict[str, list[str]] = {}
    for w in warnings:
        groups.setdefault(key(w), []).append(w)
    out = []
    for k, ws in groups.items():
        found = [re.search(r"\bstrip (\S+)", w) for w in ws]
        ids = [m.group(1) for m in found if m is not None]
        # "strip *" in the key without a strip in each warning: "xstrip *" (no word start)
        if len(ws) < at_least or "strip *" not in k or len(ids) < len(ws):
            out += ws
            continue
        out.append(f"{len(ws)} strips: {ws[0]}; the same for {id_list(ids[1:])}")
    return out


def render_adjustment(rep: AdjustmentReport | Mapping[str, Any]) -> str:
    """The printed summary of an independent-model adjustment (its report, typed)."""
    a = rep if isinstance(rep, AdjustmentReport) else AdjustmentReport.from_dict(rep)
    c = a.counts
    lines = ["[[Adjustment]] independent models, 7 parameters each"]
    lines += wrap(f"{a.source}: {plural(c['models'], 'model')}, {plural(c['points'], 'point')}, "
                  f"{c['rows']} model points used; control {c['control_points']}, "
                  f"check {c['check_points']}")
    lines += [f"  datum: {a.datum}" + ("" if a.datum == "control" else
                                       ", first model held fixed; control not used"),
              f"  iterations {a.iterations}" + ("" if a.converged else ", NOT converged"),
              f"  sigma0 a posteriori {ratio(a.sigma0)}, degrees of freedom {a.dof}"]
    if a.residual_rms:
        lines.append(f"  model-coordinate residual RMS (mm)  {xyz_mm(a.residual_rms)}")
    chk = a.check_points
    if chk.rmse:
        lines.append(f"  check-point RMSE (mm) over {chk.count}  {xyz_mm(chk.rmse)}")
    else:
        lines.append("  check-point RMSE: no check points with reference coordinates")
    lines += control_lines(a.control_tests)
    return "\n".join(lines)


def _before_after(b: AdjustmentReport, a: AdjustmentReport) -> list[str]:
    lines = [f"  datum: {b.datum}" + ("" if b.datum == "control" else
                                     ", first model held fixed: no usable control"),
             f"  {'':<28}{'before':>14}{'after':>14}"]
    lines.append(f"  {'sigma0':<28}{ratio(b.sigma0):>14}{ratio(a.sigma0):>14}")
    if b.residual_rms and a.residual_rms:
        for k in "xyz":
            lines.append(f"  {'residual RMS (mm) ' + k:<28}{1000 * b.residual_rms[k]:>14.1f}"
                         f"{1000 * a.residual_rms[k]:>14.1f}")
    cb, ca = b.check_points.rmse, a.check_points.rmse
    if cb and ca:
        for k in "xyz":
            lines.append(f"  {'check-point RMSE (mm) ' + k:<28}{1000 * cb[k]:>14.1f}"
                         f"{1000 * ca[k]:>14.1f}")
        lines.append(f"  over {plural(a.check_points.count, 'check point')}")
    else:
        lines.append("  check-point RMSE: no check points with reference coordinates")
    return lines


def _blunders(rep: SolveReport, full: bool = True) -> list[str]:
    snoop = rep.estimation.get("snooping", True)
    robust = rep.estimation.get("robust", "none")
    if not snoop and robust == "none":
        return ["  off (estimation.snooping: false)"]
    found = rep.blunders
    limit = 20 if full else SHOWN_BLUNDERS
    lines = []
    if rep.method == "rigorous":
        lines += wrap("screened on the tie-pair discrepancies; both model points of a rejected pair "
                      "left the adjustment")
    worst = sorted(found, key=lambda b: -b.normalised_residual)[:limit]
    lines.append(f"  {plural(len(found), 'tie pair')} rejected"
                 + (f", the worst {len(worst)} shown" if len(worst) < len(found) else "")
                 + (":" if found else ""))
    if worst:
        lines.append(f"  {'point':<10}{'models':<22}{'|w|':>5}{'x':>8}{'y':>8}{'z':>8}  found in")
        lines.append(f"  {'':<10}{'':<22}{'':>5}{'residual (mm)':>24}")
    for b in worst:
        models = f"{b.models[0]} / {b.models[1]}"
        res = "".join(f"{1000 * v:8.1f}" for v in b.residual)
        where = b.solution + (" (kept)" if b.kept else "")
        lines.append(f"  {b.point:<10}{models:<22}{b.normalised_residual:>5.1f}{res}  {where}")
    if any(b.kept for b in worst):
        lines += wrap("(kept): the pair is rejected but its point stays in the adjustment, which "
                      "its models need")
    if len(found) > len(worst):
        lines.append(f"  ... {len(found) - len(worst)} more in the JSON report (blunders)")
    if rep.reliability is not None:
        lines += wrap(rep.reliability.summary())
    return lines


def control_lines(tests: ControlTests | None) -> list[str]:
    """The [[Control]] section from the data snooping of the control (none: no lines)."""
    if tests is None:
        return []
    crit = ", ".join(f"{float(v):.2f}" for v in tests.critical_w.values())
    lines = [""] + wrap(f"[[Control]] data snooping of the control ({tests.source}, "
                        f"{tests.adjustment} adjustment, alpha0 {float(tests.alpha0):g}, "
                        f"critical |w| {crit})", "")
    mdb = "  ".join(f"{k} {1000 * v:.0f}" for k, v in tests.mdb_m.items() if v is not None)
    lines += wrap(f"{int(tests.tested)} control points tested; minimal detectable blunder, "
                  f"median (mm): {mdb or '-'}")
    if untestable := list(tests.untestable):
        lines += wrap(f"not testable (redundancy ~ 0): {listing(untestable)}")
    if not tests.rejected:
        kept = tests.largest_kept
        lines.append("  none rejected" + ("" if kept is None else
                                          f" (largest |w| {float(kept.normalised_residual):.1f}"
                                          f" at {kept.point})"))
        return lines
    lines.append(f"  {len(tests.rejected)} rejected, left out of the datum:")
    lines.append(f"  {'point':<12}{'|w|':>7}{'residual x':>12}{'y':>9}{'z':>9}"
                 f"{'error after x':>15}{'y':>9}{'z':>9}  (mm)")
    for p in tests.rejected:
        res = "".join(_mm(v, w) for v, w in zip(p.residual, (12, 9, 9)))
        err = "".join(_mm(v, w) for v, w in zip(p.error_after or (None,) * 3, (15, 9, 9)))
        lines.append(f"  {str(p.point):<12}{float(p.normalised_residual):>7.1f}{res}{err}")
    return lines


def _mm(v: float | None, width: int) -> str:
    """A length in m as mm with one decimal (``-``: not given, NaN)."""
    return (f"{'-':>{width}}" if v is None or not math.isfinite(float(v))
            else f"{1000 * float(v):>{width}.1f}")
