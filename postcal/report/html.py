"""The HTML page of ``postcal report`` (report.html), from the JSON report and its figures.

One self-contained page: the headline results, the parameter table, the strips that fail a
test, the blunders, the warnings, every figure embedded (base64 PNG) and the text summary.
"""

from __future__ import annotations

import base64
import html
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..results.report import SolveReport
from .plots import Figure, block_label, unit_scale
from .text import (
    COMBINED_LEGEND,
    as_report,
    decimals,
    plural,
    ratio,
    reading,
    render_text,
    strip_flags,
    strip_table,
    uncorrected,
)


def _section_links(text: str, sections: set[str]) -> str:
    """Escaped text whose ``[[Name]]`` become links to the page's section of that name (to the
    text summary when the page has none)."""
    def link(m: re.Match[str]) -> str:
        key = m.group(1).lower().replace(" ", "-")
        target = key if key in sections else "summary"
        return f'<a href="#{target}">{m.group(1)}</a>'

    return re.sub(r"\[\[([A-Za-z ]+)\]\]", link, html.escape(text))


def headline(report: SolveReport | Mapping[str, Any]) -> list[tuple[str, str]]:
    """The results a reader looks for first: sigma0, global test, check-point RMSE."""
    rep = as_report(report)
    blk = rep.block
    rows = [("sigma0 a posteriori, block", f"{ratio(blk.sigma0)} with {blk.dof} degrees of "
                                           "freedom")]
    g = blk.global_test
    if g is not None and not g.applicable:
        rows.append(("global test", f"not applicable ({g.reason})"))
    elif g is not None:
        rows.append(("global test", f"{'passed' if g.passed else 'FAILED'}: chi2 "
                                    f"{g.statistic:.1f}, p = {g.p_value:.2g}, alpha {g.alpha}"))
    if rep.before is not None and rep.after is not None and rep.after.check_points.rmse:
        b, a = rep.before.check_points.rmse or {}, rep.after.check_points.rmse
        rows.append((f"check-point RMSE before / after (mm), {rep.after.check_points.count} points",
                     "  ".join(f"{k.upper()} {1000 * b[k]:.1f} / {1000 * a[k]:.1f}" for k in "xyz")))
    rb, ra = blk.rms_before, blk.rms_after
    rows.append(("discrepancy RMS before / after (mm)",
                 "  ".join(f"{k.upper()} {1000 * rb[k]:.1f} / {1000 * ra[k]:.1f}" for k in "xyz")))
    c = rep.counts
    rows.append(("block", f"{plural(c.strips, 'strip')}, {plural(c.models, 'model')}, "
                          f"{plural(c.points, 'point')}"))
    flags = strip_flags(rep)
    rows.append(("strips that fail a test", f"{len(flags)} of {len(rep.strips)}"))
    rows.append(("tie pairs rejected as blunders", str(len(rep.blunders))))
    if left := uncorrected(rep):
        rows.append(("rows not corrected", left))
    return rows


def html_page(report: dict[str, Any], figures: list[Figure], folder: str | Path,
              words: Mapping[str, str] | None = None) -> str:
    """One self-contained page: the headline results, the parameter table (value, sd with the
    sd's decimals, t, significance), the strips that fail a test, the blunders, the warnings
    (linked to their sections), every figure embedded, and the full text summary (``words``:
    how it names settings, :func:`~postcal.report.text.render_text`).  The report is read
    once, by :meth:`~postcal.results.report.SolveReport.from_dict`."""
    folder = Path(folder)
    esc = html.escape
    rep = SolveReport.from_dict(report)
    unit_a = rep.angle_unit
    head = "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in headline(rep))
    rows = []
    for p in rep.block.parameters:
        k, unit = unit_scale(p.name, report)
        sd = None if p.sigma is None else p.sigma * k
        d = decimals(sd)
        v = "-" if p.value is None else f"{p.value * k:.{d}f}"
        s = "-" if sd is None else f"{sd:.{d}f}"
        t = "-" if p.t_value is None else f"{p.t_value:.1f}"
        sig = "-" if p.significant is None else "yes" if p.significant else "no"
        rows.append(f"<tr><td>{esc(p.name)}</td><td class=n>{v}</td><td class=n>{s}</td>"
                    f"<td class=n>{t}</td><td>{sig}</td><td>{unit}</td>"
                    f"<td>{esc(p.status.value)}</td><td>{esc(reading(p))}</td></tr>")
    legend = (f"<p>{esc(COMBINED_LEGEND)}.</p>" if any(p.status.value == "combined"
                                                        for p in rep.block.parameters) else "")
    flags = strip_flags(rep)
    strips = ("<pre class=scroll>" + esc("\n".join(strip_table(rep, unit_a, list(flags), flags))) + "</pre>"
              + "<p>fails: F the congruency test, chi2 the strip's global test</p><pre class=scroll>"
              + esc("\n".join(f"{s}: {w}" for s, w in flags.items())) + "</pre>"
              if flags else "<p>none</p>")
    found = sorted(rep.blunders, key=lambda b: -b.normalised_residual)
    brows = "".join(
        f"<tr><td>{esc(b.point)}</td><td>{esc(' / '.join(b.models))}</td>"
        f"<td class=n>{b.normalised_residual:.1f}</td>"
        + "".join(f"<td class=n>{1000 * v:.1f}</td>" for v in b.residual)
        + f"<td>{esc(b.found_in)}</td></tr>" for b in found[:50])
    blunders = (f"<p>{plural(len(found), 'tie pair')} rejected" + (", the worst 50 shown" if len(found) > 50
                                                          else "") + "</p>"
                + ("<table><tr><th>point</th><th>models</th><th>|w|</th><th>x (mm)</th>"
                   f"<th>y (mm)</th><th>z (mm)</th><th>found in</th></tr>{brows}</table>"
                   if found else ""))
    sections = {"result", "parameters", "strips", "blunders", "warnings", "figures", "summary"}
    warn = "".join(f"<li>{_section_links(w, sections)}</li>" for w in rep.warnings) \
        or "<li>none</li>"
    figs = []
    for f in figures:
        data = base64.b64encode((folder / f.name).read_bytes()).decode("ascii")
        figs.append(f'<figure><img alt="{esc(f.caption)}" src="data:image/png;base64,{data}">'
                    f"<figcaption>{esc(f.caption)}</figcaption></figure>")
    n_strips = len(rep.strips)
    shown = sum(f.name.startswith("histograms_strip_") for f in figures)
    strip_note = (f"<p>Per-strip figures of {shown} of {plural(n_strips, 'strip')} (those that fail a test, "
                  "worst first; <code>postcal report --per-strip</code> draws every strip).</p>"
                  if shown < n_strips else "")
    title = f"postcal: {block_label(report)} ({rep.method} method)"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{esc(title)}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; color: #222; background: #fff; max-width: 80em; }}
table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #bbb; padding: 2px 8px; }}
th {{ text-align: left; background: #f0f0f0; }} td.n {{ text-align: right;
font-variant-numeric: tabular-nums; }}
pre {{ background: #f4f4f4; padding: 1em; overflow-x: auto; font-size: 12px; }}
pre.scroll {{ max-height: 30em; overflow-y: auto; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; border: 1px solid #ddd; }}
</style></head><body>
<h1>{esc(title)}</h1>
<h2 id="result">Result</h2>
<table>{head}</table>
<h2 id="parameters">Block-wide parameters (angles in {esc(unit_a)}, p in um)</h2>
<table><tr><th>name</th><th>value</th><th>sd</th><th>t</th><th>significant</th><th>unit</th>
<th>status</th><th>note</th></tr>
{''.join(rows)}</table>
{legend}
<h2 id="warnings">Warnings</h2><ul>{warn}</ul>
<h2 id="strips">Strips that fail a test</h2>
{strips}
<h2 id="blunders">Blunders</h2>
{blunders}
<h2 id="figures">Figures</h2>
{strip_note}
{''.join(figs)}
<h2 id="summary">Summary</h2><pre>{esc(render_text(rep, full=True, words=words, solver=True))}</pre>
</body></html>
"""
