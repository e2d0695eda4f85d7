"""[[Congruency]] of the summary: the congruency tests of the strips in the words of the tests
made (:func:`congruency_lines`): which strips were testable and why the others not, the
overall test, each strip against the rest (with two strips tested, the overall test itself),
what was rejected, and what the block-wide solution used and why.
"""

from __future__ import annotations

from collections.abc import Mapping

from ..results.report import CongruencyRecord
from ..results.solution import FTest
from .lines import SHOWN_STRIPS, id_list, plural, wrap


def congruency_lines(c: CongruencyRecord | None, n_strips: int, full: bool,
                block_from: str = "") -> list[str]:
    """[[Congruency]] in the words of the tests made: which strips were testable (and why the
    others not), the overall test, each strip against the rest (with two strips tested: the
    overall test itself), what was rejected, and what the block-wide solution used and why."""
    if c is None:
        return ["  one strip: nothing to compare"]
    o = c.overall
    lines = wrap(f"common set {', '.join(c.parameters)}")
    lines += _tested_strips(c, n_strips, full)
    if o.F is None:
        lines.append(f"  overall: not testable (df {o.df1}, {o.df2})")
    else:
        verdict = "congruent" if o.passed else "NOT congruent"
        lines.append(f"  overall F({o.df1}, {o.df2}) = {o.F:.3f}, p = {o.p_value:.2g}: "
                     f"{verdict} at alpha {o.alpha}")
    tested = {sid: t for sid, t in c.per_strip.items() if t.F is not None}
    if len(c.tested) == 2:
        lines += wrap("with two strips tested, each against the rest is the overall test: one "
                      "test, which cannot say which of the two differs")
    else:
        lines += _strip_by_strip(c, tested, full)
    if c.rejected:
        fin = c.final
        rest = "" if fin.F is None else (f"; the rest: F({fin.df1}, {fin.df2}) = "
                                         f"{fin.F:.3f}, p = {fin.p_value:.2g}")
        lines += wrap(f"rejected, least congruent first: {id_list(list(c.rejected))}{rest}")
    return lines + _used(c, n_strips, full, block_from)


def _tested_strips(c: CongruencyRecord, n_strips: int, full: bool) -> list[str]:
    """Which strips the tests compare, and why the others are not tested."""
    if not c.excluded:
        return [f"  strips tested: {'both strips' if n_strips == 2 else 'all ' + plural(n_strips, 'strip')}"]
    ids = list(c.tested)
    lines = wrap(f"strips tested: {len(ids)} of {plural(n_strips, 'strip')}"
                 + (f": {', '.join(ids) if full else id_list(ids)}" if ids else ""))
    by_reason: dict[str, list[str]] = {}
    for sid, why in c.excluded.items():
        by_reason.setdefault(why, []).append(sid)
    for why, left in by_reason.items():
        lines += wrap(f"not tested ({why}): {', '.join(left) if full else id_list(left)}")
    return lines


def _strip_by_strip(c: CongruencyRecord, tested: Mapping[str, FTest], full: bool) -> list[str]:
    """Each strip against the rest, under the multiple-test control."""
    lines: list[str] = []
    mt = c.multiple_testing
    if mt and mt.get("procedure"):
        lines += wrap(f"each strip against the rest: {mt['controls']} at alpha {mt['alpha']} over "
                      f"the strips tested, {plural(mt['rounds'], 'round')}; p adjusted in brackets")
    bad = {sid: t for sid, t in tested.items() if not t.passed}
    shown = tested if full else dict(sorted(bad.items(), key=lambda kv: kv[1].p_value or 0.0)
                                     [:SHOWN_STRIPS])
    for sid, t in shown.items():
        verdict = "congruent" if t.passed else "NOT congruent"
        adj = f" [{t.p_adjusted:.2g}]" if t.p_adjusted is not None else ""
        lines.append(f"  strip {sid} against the rest: F({t.df1}, {t.df2}) = {t.F:.3f}, "
                     f"p = {t.p_value:.2g}{adj}: {verdict}")
    if not full and tested:
        lines.append(f"  {plural(len(tested), 'strip')} tested one by one against the rest, "
                     f"{len(bad)} not congruent" + (f", the worst {len(shown)} shown above"
                                                    if len(shown) < len(bad) else ""))
    return lines


def _used(c: CongruencyRecord, n_strips: int, full: bool, block_from: str) -> list[str]:
    """What the block-wide solution used, and why nothing was left out where the overall test
    failed."""
    failed = c.final.passed is False
    untested = [s for s in c.excluded if s in c.used]
    if len(c.used) == n_strips:
        if block_from == "all":
            why = "estimation.block_from is all"
        elif failed and len(c.tested) == 2:
            why = "the strips fail the overall test, but of two tested neither can be singled out"
        elif failed:
            why = ("the strips fail the overall test, but no single strip's adjusted p is below "
                   f"alpha {c.final.alpha}")
        else:
            why = ""
        text = f"block-wide from {'both strips' if n_strips == 2 else 'all ' + plural(n_strips, 'strip')}"
        if untested:
            text += f" ({id_list(untested)} untested, used as they are)"
        return wrap(text + (f": none left out, {why}" if why else ""))
    left = [s for s in list(c.tested) + list(c.excluded) if s not in c.used]
    return wrap(f"block-wide from {len(c.used)} of {plural(n_strips, 'strip')}"
                + (f"; left out: {id_list(left) if not full else ', '.join(left)}" if left else ""))
