"""Figures and the HTML page of ``postcal report``, drawn from the JSON report alone.

matplotlib is an optional dependency (``pip install 'postcal[plot]'``); :func:`require_matplotlib`
says how to get it.  Every plotting function takes the report mapping and returns the figure and
the numbers it drew (so that tests can check the figure against its data).
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .parameters import RO_NAMES

CMAP = "RdBu_r"  # one diverging colour map for every signed quantity
DPI = 100
QUANTITIES = ("DZ3-DZ1", "DX1-DX3", "DY3-DY1", "DY2")


def require_matplotlib():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError("figures need matplotlib: pip install 'postcal[plot]' (nothing else "
                         "changes without it)") from None
    return plt


@dataclass(frozen=True)
class Figure:
    name: str  # file name (png)
    caption: str
    data: dict  # the numbers drawn


def _title(report: dict, what: str) -> str:
    return f"{Path(report['source']).name}: {report['method']} method - {what}"


def _unit_scale(name: str, report: dict) -> tuple[float, str]:
    """Display factor and unit of a parameter (the summary's: angle unit of the report, um)."""
    from .report import _scale

    return _scale("rad" if name in RO_NAMES else "um", report["config"]["display"]["angle_unit"])


def histograms(report: dict, strip: str | None = None):
    """DZ3-DZ1, DX1-DX3, DY3-DY1, DY2 before and after the correction (mm), with the mean
    value the parameters predict marked; one count per tie triplet."""
    plt = require_matplotlib()
    j = report["figures"]["junctions"]
    sel = np.array([strip is None or s == strip for s in j["strip"]], dtype=bool)
    fig, axes = plt.subplots(2, 2, figsize=(9, 6.5), dpi=DPI)
    counts = {}
    for ax, q in zip(axes.ravel(), QUANTITIES):
        before = 1000 * np.asarray(j["before"][q])[sel]
        after = 1000 * np.asarray(j["after"][q])[sel]
        pred = 1000 * np.asarray(j["predicted"][q])[sel]
        both = np.concatenate([before, after]) if before.size else np.zeros(1)
        bins = np.histogram_bin_edges(both, bins=min(30, max(5, before.size // 3)))
        hb, _, _ = ax.hist(before, bins=bins, histtype="stepfilled", color="0.75", label="before")
        ha, _, _ = ax.hist(after, bins=bins, histtype="step", color="C0", linewidth=1.8,
                           label="after")
        if pred.size:
            ax.axvline(pred.mean(), color="C3", linestyle="--", label=f"predicted {pred.mean():.0f}")
        ax.set_xlabel(f"{q} (mm)")
        ax.set_ylabel("tie triplets")
        ax.legend(fontsize=8, frameon=False)
        counts[q] = {"before": int(hb.sum()), "after": int(ha.sum())}
    where = "block" if strip is None else f"strip {strip}"
    fig.suptitle(_title(report, f"junction discrepancies, {where} ({int(sel.sum())} tie triplets)"))
    fig.tight_layout()
    return fig, {"counts": counts, "triplets": int(sel.sum())}


def vectors(report: dict, which: str):
    """Tie-pair discrepancies over the block: planimetric arrows, height as colour (mm)."""
    plt = require_matplotlib()
    p = report["figures"]["pairs"]
    x, y = np.asarray(p["x"]), np.asarray(p["y"])
    V = 1000 * np.asarray(p[which]).reshape(-1, 3)
    both = 1000 * np.vstack([np.asarray(p["before"]).reshape(-1, 3), np.asarray(p["after"]).reshape(-1, 3)])
    x0, y0 = (np.floor(x.min() / 1000) * 1000, np.floor(y.min() / 1000) * 1000) if x.size else (0, 0)
    zlim = float(np.percentile(np.abs(both[:, 2]), 98)) or 1.0
    plen = float(np.percentile(np.hypot(both[:, 0], both[:, 1]), 90)) or 1.0
    extent = max(np.ptp(x), np.ptp(y), 1.0)
    scale = plen / (0.04 * extent)  # the 90th percentile arrow is 4 % of the block
    fig, ax = plt.subplots(figsize=(9, 7), dpi=DPI)
    q = ax.quiver(x - x0, y - y0, V[:, 0], V[:, 1], V[:, 2], cmap=CMAP, clim=(-zlim, zlim),
                  angles="xy", scale_units="xy", scale=scale, width=0.002)
    key = float(f"{plen:.1g}")
    ax.quiverkey(q, 0.80, 0.04, key, f"{key:g} mm", labelpos="E", coordinates="axes",
                 fontproperties={"size": 8})
    cb = fig.colorbar(q, ax=ax, shrink=0.8)
    cb.set_label("DZ (mm)")
    ax.set_aspect("equal")
    ax.set_xlabel(f"X - {x0:.0f} (m)")
    ax.set_ylabel(f"Y - {y0:.0f} (m)")
    shown = f"every {p['every']}th of {p['total']}" if p["every"] > 1 else f"all {p['total']}"
    ax.set_title(_title(report, f"tie-pair discrepancies {which} correction ({shown})"), fontsize=10)
    fig.tight_layout()
    return fig, {"arrows": int(x.size), "scale_mm": key}


def _base_values(params: dict, rows: int) -> np.ndarray:
    from .parameters import base_names, parameterisation

    names = [n for n, p in params.items() if p["status"] == "estimated"
             and not p.get("note", "").startswith("derived")]
    if not names:
        return np.zeros(len(base_names(rows)))
    T = parameterisation(names, rows).T
    return T @ np.array([params[n]["value"] for n in names])


def deformation(report: dict, strip: str | None = None):
    """The estimated deformation of one model (flat, nominal geometry) over the model area:
    X, Y arrows and Z contours, in mm."""
    from .design import model_jacobian

    plt = require_matplotlib()
    g = report["figures"]["geometry"]
    rows = report["config"]["p_field"]["rows"]
    params = (report["block"] if strip is None else report["strips"][strip])["parameters"]
    u = _base_values(params, rows)
    b, h, f = g["base"], g["height"], g["focal_length"]
    half = 1.15 * max(abs(v) for v in g["y_nodes"]) * abs(h) / f
    X, Y = np.meshgrid(np.linspace(-0.1 * b, 1.1 * b, 25), np.linspace(-half, half, 25))
    q = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, h)])
    mL, nL, mR = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2], (q[:, 0] - b) / q[:, 2]
    J = model_jacobian(mL, nL, mR, nL, q[:, 2], np.full(X.size, b), f, g["x_node"],
                       np.asarray(g["y_nodes"]), report["config"]["model"]["y_convention"])
    d = 1000 * (J @ u)
    fig, ax = plt.subplots(figsize=(6.5, 8), dpi=DPI)
    lim = float(np.abs(d[:, 2]).max()) or 1.0
    cs = ax.contourf(X, Y, d[:, 2].reshape(X.shape), levels=15, cmap=CMAP, vmin=-lim, vmax=lim)
    fig.colorbar(cs, ax=ax, shrink=0.8).set_label("dZ (mm)")
    plen = float(np.hypot(d[:, 0], d[:, 1]).max()) or 1.0
    qv = ax.quiver(X, Y, d[:, 0].reshape(X.shape), d[:, 1].reshape(X.shape), angles="xy",
                   scale_units="xy", scale=plen / (0.08 * b))
    key = float(f"{plen:.1g}")
    ax.quiverkey(qv, 0.06, 0.03, key, f"{key:g} mm (X, Y)", labelpos="E", coordinates="axes",
                 fontproperties={"size": 8})
    ax.plot([0, b], [0, 0], "k^", markersize=9)
    ax.set_aspect("equal")
    ax.set_xlabel("model X along the base (m)")
    ax.set_ylabel("model Y (m)")
    where = "block-wide parameters" if strip is None else f"strip {strip}"
    ax.set_title(_title(report, f"deformation of one model, {where}"), fontsize=10)
    fig.tight_layout()
    return fig, {"max_dz_mm": float(np.abs(d[:, 2]).max()), "max_dxy_mm": plen}


def parameters(report: dict):
    """Each parameter per strip with its error bar, beside the block-wide value."""
    plt = require_matplotlib()
    blk = report["block"]["parameters"]

    def estimated(params: dict) -> list[str]:
        return [n for n, p in params.items()
                if p["status"] == "estimated" and not p.get("note", "").startswith("derived")]

    names = estimated(blk)
    for sol in report["strips"].values():  # strips may tie rows that the block separates
        names += [n for n in estimated(sol["parameters"]) if n not in names]
    strips = list(report["strips"])
    ncol = 3
    nrow = max(1, int(np.ceil(len(names) / ncol)))
    fig, axes = plt.subplots(nrow, ncol, figsize=(11, 2.6 * nrow + 0.8), dpi=DPI, squeeze=False)
    drawn = {}
    for ax, n in zip(axes.ravel(), names):
        k, unit = _unit_scale(n, report)
        vals = [report["strips"][s]["parameters"].get(n, {}) for s in strips]
        xs = [i for i, v in enumerate(vals) if v.get("value") is not None]
        ys = [vals[i]["value"] * k for i in xs]
        es = [(vals[i]["sigma"] or 0) * k for i in xs]
        ax.errorbar(xs, ys, yerr=es, fmt="o", color="C0", capsize=3, markersize=4)
        if blk.get(n, {}).get("value") is not None:
            bv, bs = blk[n]["value"] * k, (blk[n]["sigma"] or 0) * k
            ax.axhline(bv, color="C3")
            ax.axhspan(bv - bs, bv + bs, color="C3", alpha=0.15)
        else:
            ax.text(0.5, 0.92, "not estimated block-wide", transform=ax.transAxes, ha="center",
                    fontsize=7, color="C3")
        ax.set_title(f"{n} ({unit})", fontsize=9)
        ax.set_xticks(range(len(strips)))
        ax.set_xticklabels(strips, rotation=90 if len(strips) > 6 else 0, fontsize=7)
        ax.set_xlim(-0.6, len(strips) - 0.4)
        drawn[n] = len(xs)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    fig.suptitle(_title(report, "parameters per strip (error bars: sd) and block-wide (red)"))
    fig.tight_layout()
    return fig, {"parameters": drawn}


def correlations(report: dict):
    plt = require_matplotlib()
    c = report["block"]["correlations"]
    names, C = c["names"], np.asarray(c["matrix"], dtype=float)
    fig, ax = plt.subplots(figsize=(6.5, 5.5), dpi=DPI)
    im = ax.imshow(C if C.size else np.zeros((1, 1)), cmap=CMAP, vmin=-1, vmax=1)
    fig.colorbar(im, ax=ax, shrink=0.8).set_label("correlation")
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=90, fontsize=8)
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names, fontsize=8)
    for i in range(len(names)):
        for j in range(len(names)):
            ax.text(j, i, f"{C[i, j]:.2f}", ha="center", va="center", fontsize=6)
    ax.set_title(_title(report, "correlations, block-wide"), fontsize=10)
    fig.tight_layout()
    return fig, {"size": len(names)}


def check_points(report: dict, kind: str = "check"):
    """Errors at the check points (residuals at the control points, ``kind="control"``) before
    and after the correction and re-adjustment (rigorous method)."""
    plt = require_matplotlib()
    adj = report["adjustment"]
    if kind == "check":
        before = adj["before"]["check_points"]["errors"]
        after = adj["after"]["check_points"]["errors"]
    else:
        before = adj["before"].get("control_residuals") or {}
        after = adj["after"].get("control_residuals") or {}
    names = sorted(set(before) & set(after))

    def mm(v):
        return np.nan if v is None else 1000 * v

    fig, axes = plt.subplots(3, 1, figsize=(10, 7), dpi=DPI, sharex=True)
    for i, (ax, k) in enumerate(zip(axes, "XYZ")):
        ax.bar(np.arange(len(names)) - 0.2, [mm(before[n][i]) for n in names], 0.4,
               color="0.7", label="before")
        ax.bar(np.arange(len(names)) + 0.2, [mm(after[n][i]) for n in names], 0.4,
               color="C0", label="after")
        ax.set_ylabel(f"{k} {'error' if kind == 'check' else 'residual'} (mm)")
        ax.axhline(0, color="k", linewidth=0.5)
    axes[0].legend(fontsize=8, frameon=False, ncol=2)
    step = max(1, len(names) // 40)
    axes[-1].set_xticks(range(0, len(names), step))
    axes[-1].set_xticklabels(names[::step], rotation=90, fontsize=7)
    what = "check-point errors" if kind == "check" else "control-point residuals (empty: not controlled)"
    fig.suptitle(_title(report, f"{what} before and after correction and re-adjustment"))
    fig.tight_layout()
    return fig, {"points": len(names)}


def render(report: dict, out_dir: str | Path) -> list[Figure]:
    """Every figure of a report as PNG files in ``out_dir``."""
    plt = require_matplotlib()
    out = Path(out_dir)
    jobs = [("histograms_block.png", "Junction discrepancies, block", lambda: histograms(report))]
    for s in report["strips"]:
        jobs.append((f"histograms_strip_{_safe(s)}.png", f"Junction discrepancies, strip {s}",
                     lambda s=s: histograms(report, s)))
    jobs += [("vectors_before.png", "Discrepancies before correction", lambda: vectors(report, "before")),
             ("vectors_after.png", "Discrepancies after correction", lambda: vectors(report, "after")),
             ("deformation_block.png", "Deformation of one model, block-wide",
              lambda: deformation(report))]
    for s, sol in report["strips"].items():
        if any(p["status"] == "estimated" for p in sol["parameters"].values()):
            jobs.append((f"deformation_strip_{_safe(s)}.png", f"Deformation of one model, strip {s}",
                         lambda s=s: deformation(report, s)))
    jobs += [("parameters.png", "Parameters per strip and block-wide", lambda: parameters(report)),
             ("correlations.png", "Correlations", lambda: correlations(report))]
    if "adjustment" in report and report["adjustment"]["before"]["check_points"]["errors"]:
        jobs.append(("check_points.png", "Check-point errors", lambda: check_points(report)))
    if "adjustment" in report and report["adjustment"]["after"].get("control_residuals"):
        jobs.append(("control_points.png", "Control-point residuals",
                     lambda: check_points(report, "control")))
    from .reading import atomic_write

    figures = []
    for name, caption, make in jobs:
        fig, data = make()
        atomic_write(out / name, lambda h, fig=fig: fig.savefig(h, format="png", dpi=DPI))
        plt.close(fig)
        figures.append(Figure(name, caption, data))
    return figures


def _safe(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in str(s))


def html_page(report: dict, figures: list[Figure], folder: str | Path) -> str:
    """One self-contained page: the summary tables, the warnings, every figure embedded."""
    from .report import render_text

    folder = Path(folder)
    esc = html.escape
    rows = []
    for n, p in report["block"]["parameters"].items():
        k, unit = _unit_scale(n, report)
        v = "-" if p["value"] is None else f"{p['value'] * k:.4g}"
        sd = "-" if p["sigma"] is None else f"{p['sigma'] * k:.3g}"
        rows.append(f"<tr><td>{esc(n)}</td><td>{v}</td><td>{sd}</td><td>{unit}</td>"
                    f"<td>{esc(p['status'])}</td><td>{esc(p.get('note', ''))}</td></tr>")
    warn = "".join(f"<li>{esc(w)}</li>" for w in report["warnings"]) or "<li>none</li>"
    figs = []
    for f in figures:
        data = base64.b64encode((folder / f.name).read_bytes()).decode("ascii")
        figs.append(f'<figure><img alt="{esc(f.caption)}" src="data:image/png;base64,{data}">'
                    f"<figcaption>{esc(f.caption)}</figcaption></figure>")
    title = f"postcal: {Path(report['source']).name} ({report['method']} method)"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{esc(title)}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; color: #222; background: #fff; }}
table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #bbb; padding: 2px 8px; }}
pre {{ background: #f4f4f4; padding: 1em; overflow-x: auto; font-size: 12px; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; border: 1px solid #ddd; }}
</style></head><body>
<h1>{esc(title)}</h1>
<h2>Block-wide parameters</h2>
<table><tr><th>name</th><th>value</th><th>sd</th><th>unit</th><th>status</th><th>note</th></tr>
{''.join(rows)}</table>
<h2>Warnings</h2><ul>{warn}</ul>
<h2>Figures</h2>
{''.join(figs)}
<h2>Summary</h2><pre>{esc(render_text(report))}</pre>
</body></html>
"""


def write_report(report: dict, out_dir: str | Path) -> tuple[Path, list[Figure]]:
    """Figures and report.html in ``out_dir`` (created)."""
    from .reading import atomic_write

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not report.get("figures"):
        raise InputError("the report holds no figure data (it was written by an older postcal); "
                         "solve the block again")
    figures = render(report, out)
    page = html_page(report, figures, out)
    atomic_write(out / "report.html", lambda h: h.write(page.encode("utf-8")))
    return out / "report.html", figures


def png_size(data: bytes) -> tuple[int, int]:
    """Width and height of a PNG from its IHDR chunk (ValueError if it is not a PNG)."""
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        raise ValueError("not a PNG file")
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


__all__ = ["render", "write_report", "html_page", "png_size", "histograms", "vectors",
           "deformation", "parameters", "correlations", "check_points"]
