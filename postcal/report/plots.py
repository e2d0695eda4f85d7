"""The figures of ``postcal report``, drawn with matplotlib from the JSON report alone.

matplotlib is an optional dependency (extra ``plot``); :func:`require_matplotlib`
says how to get it.  Every plotting function takes the report mapping and returns the figure and
the numbers it drew (so that tests can check the figure against its data); what a figure draws
is computed in :mod:`postcal.report.figure_data`.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.parameters import RO_NAMES
from ..errors import InputError
from ..results.records import SolutionRecord
from .figure_data import (
    JUNCTION_QUANTITIES,
    MAX_EQUAL_ASPECT,
    deformation_field,
    grid_means,
    parameter_value,
    remove_similarity,
    report_junctions,
    unpack_hist,
)
from .text import display_scale

if TYPE_CHECKING:
    from matplotlib.figure import Figure as MplFigure

    Drawing = tuple[MplFigure, dict[str, Any]]  # a figure and the numbers it draws

CMAP = "RdBu_r"  # one diverging colour map for every signed quantity
DPI = 100
MAX_TICK_LABELS = 25  # strip labels on an axis at most


def require_matplotlib() -> ModuleType:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError("figures need matplotlib, which is not installed in this Python "
                         f"({sys.executable}): install it there with `pip install matplotlib` "
                         "(in a clone of postcal: `pip install -e '.[plot]'`); nothing else "
                         "changes without it") from None
    return plt


@dataclass(frozen=True)
class Figure:
    """A figure drawn into a PNG file, as the page shows it."""

    name: str  # file name (png)
    caption: str
    data: dict[str, Any]  # the numbers drawn


def block_label(report: dict[str, Any]) -> str:
    """The block's name for titles: the file name, with its folder when the file has the
    generic name block.csv (every block of a batch is a ``block.csv``)."""
    src = Path(str(report["source"]))
    if src.name == "block.csv" and src.parent.name not in ("", "."):
        return f"{src.parent.name}/{src.name}"
    return src.name


def _title(report: dict[str, Any], what: str) -> str:
    """Two lines (never cut off): what is drawn, then block and method."""
    return f"{what}\n{block_label(report)}, {report['method']} method"


def _plan_height(x: np.ndarray, y: np.ndarray, width: float) -> float:
    """Figure height (in) for a plan view of ``width`` in (colour bar included) that fits the
    block's aspect ratio, between 4 and 9 in."""
    if x.size < 2:
        return 7.0
    ratio = max(float(np.ptp(y)), 1.0) / max(float(np.ptp(x)), 1.0)
    ratio = float(np.clip(ratio, 1 / MAX_EQUAL_ASPECT, MAX_EQUAL_ASPECT))
    return float(np.clip(width * ratio + 2.0, 4.0, 9.0))


ARROW_INCHES = 0.3  # length on paper of the 90th-percentile arrow


def _plan_aspect(ax: Any, x: np.ndarray, y: np.ndarray) -> bool:
    """X and Y to one scale, unless the block is so long that it would be a thin line: then the
    axes are stretched (and the x label says so).  Arrows are drawn in paper units (their
    direction on paper is their direction on the ground either way).  True if to scale."""
    ratio = (max(float(np.ptp(y)), 1.0) / max(float(np.ptp(x)), 1.0)) if x.size > 1 else 1.0
    if max(ratio, 1 / ratio) <= MAX_EQUAL_ASPECT:
        ax.set_aspect("equal")
        return True
    ax.set_aspect("auto")
    return False


def _integer_counts(ax: Any, axis: str = "y") -> None:
    from matplotlib.ticker import MaxNLocator

    (ax.yaxis if axis == "y" else ax.xaxis).set_major_locator(MaxNLocator(integer=True))


def unit_scale(name: str, report: dict[str, Any]) -> tuple[float, str]:
    """Display factor and unit of a parameter (the summary's: angle unit of the report, um)."""
    return display_scale("rad" if name in RO_NAMES else "um", report["config"]["display"]["angle_unit"])


def histograms(report: dict[str, Any], strip: str | None = None) -> Drawing:
    """DZ3-DZ1, DX1-DX3, DY3-DY1, DY2 before and after the correction (mm), with the mean
    value the parameters predict marked; one count per tie triplet, fixed bins."""
    plt = require_matplotlib()
    j = report_junctions(report)
    cell = j["block"] if strip is None else j["strips"].get(str(strip), {})
    n_trip = j["triplets"] if strip is None else int(cell.get("triplets", 0))
    fig, axes = plt.subplots(2, 2, figsize=(9, 6.5), dpi=DPI)
    counts = {}
    for ax, q in zip(axes.ravel(), JUNCTION_QUANTITIES):
        edges = 1000 * np.asarray(j["bins"][q])
        n = edges.size - 1
        c = cell.get(q, {"before": [0], "after": [0], "predicted_mean": None})
        hb, ha = unpack_hist(c["before"], n), unpack_hist(c["after"], n)
        rms = {w: _rms_mm(c.get(f"rms_{w}"), h, edges) for w, h in (("before", hb), ("after", ha))}
        ax.stairs(hb, edges, fill=True, color="0.75", label=f"before, RMS {rms['before']}")
        ax.stairs(ha, edges, color="C0", linewidth=1.8, label=f"after, RMS {rms['after']}")
        if c.get("predicted_mean") is not None:
            pm = 1000 * c["predicted_mean"]
            ax.axvline(pm, color="C3", linestyle="--", label=f"predicted mean {pm:.0f} mm")
        ax.set_xlabel(f"{q} (mm)")
        ax.set_ylabel("tie triplets (count)")
        _integer_counts(ax)
        ax.legend(fontsize=8, loc="upper right", framealpha=0.85, edgecolor="none")
        counts[q] = {"before": int(hb.sum()), "after": int(ha.sum()), "rms_mm": rms}
    where = "block" if strip is None else f"strip {strip}"
    fig.suptitle(_title(report, f"Junction discrepancies, {where} ({n_trip} tie triplets; end bins "
                                "hold the values outside)"), fontsize=11)
    fig.subplots_adjust(left=0.08, right=0.98, top=0.88, bottom=0.09, hspace=0.32, wspace=0.22)
    return fig, {"counts": counts, "triplets": n_trip}


def _rms_mm(rms: float | None, counts: np.ndarray, edges: np.ndarray) -> str:
    """'12.3 mm' from the report's RMS (m); a report without it: from the bin centres ('~',
    the end bins' values at their bin)."""
    if rms is not None:
        return f"{1000 * rms:.1f} mm"
    if not counts.sum():
        return "-"
    mid = (edges[:-1] + edges[1:]) / 2
    return f"~{float(np.sqrt((counts * mid * mid).sum() / counts.sum())):.1f} mm"


def _plan_scales(report: dict[str, Any]) -> tuple[float, float]:
    """One arrow length (the 90th percentile of the planimetric discrepancies before and after
    together, mm) and one DZ range (their 98th percentile, mm) for the plan views before and
    after the correction: compared by eye, they must share their scales."""
    p = report["figures"]["pairs"]
    V = [1000 * np.asarray(p[w], dtype=float).reshape(-1, 3) for w in ("before", "after")]
    both = np.vstack(V)
    if not both.size:
        return 1.0, 1.0
    plen = float(np.percentile(np.hypot(both[:, 0], both[:, 1]), 90)) or 1.0
    zlim = float(np.percentile(np.abs(both[:, 2]), 98)) or 1.0
    return plen, zlim


def vectors(report: dict[str, Any], which: str) -> Drawing:
    """Tie-pair discrepancies over the block: planimetric arrows, height as colour (mm).

    Before and after share one arrow scale and one colour range (:func:`_plan_scales`), given
    in the key: the figures are compared by eye, and what the correction removed shows as
    arrows that shrink."""
    plt = require_matplotlib()
    p = report["figures"]["pairs"]
    x, y = np.asarray(p["x"], dtype=float), np.asarray(p["y"], dtype=float)
    V = 1000 * np.asarray(p[which], dtype=float).reshape(-1, 3)
    n_drawn = x.size
    x, y, V, cells = grid_means(x, y, V)
    x0, y0 = (np.floor(x.min() / 1000) * 1000, np.floor(y.min() / 1000) * 1000) if x.size else (0, 0)
    plen, zlim = _plan_scales(report)
    fig, ax = plt.subplots(figsize=(9, _plan_height(x, y, 7.5)), dpi=DPI)
    q = ax.quiver(x - x0, y - y0, V[:, 0], V[:, 1], V[:, 2], cmap=CMAP, clim=(-zlim, zlim),
                  angles="uv", scale_units="inches", scale=plen / ARROW_INCHES, width=0.002,
                  edgecolor="0.3", linewidth=0.3)
    key = float(f"{plen:.1g}")
    ax.quiverkey(q, 0.78, 1.02, key, f"{key:g} mm (X, Y)", labelpos="E", coordinates="axes",
                 fontproperties={"size": 9})
    cb = fig.colorbar(q, ax=ax, shrink=0.8)
    cb.set_label("DZ (mm)")
    to_scale = _plan_aspect(ax, x, y)
    ax.set_xlabel(f"X - {x0:.0f} (m)" + ("" if to_scale else "; X and Y not to one scale"))
    ax.set_ylabel(f"Y - {y0:.0f} (m)")
    shown = f"1 in {p['every']} of {p['total']}" if p["every"] > 1 else f"all {p['total']}"
    if cells:
        shown += f"; mean in each of {cells} cells"
    ax.set_title(_title(report, f"Tie-pair discrepancies {which} correction ({shown}); "
                                "same scales"), fontsize=10, loc="left")
    fig.tight_layout()
    return fig, {"arrows": int(n_drawn), "drawn": int(x.size), "cells": cells, "scale_mm": key,
                 "dz_limit_mm": zlim}


def deformation(report: dict[str, Any], strip: str | None = None) -> Drawing:
    """The estimated deformation of one model (flat, nominal geometry) over the model area,
    X, Y arrows and Z contours in mm: as estimated, and beside it what survives the block
    adjustment, the deformation less the similarity that fits it best
    (:func:`~postcal.report.figure_data.remove_similarity`: each model gets its own).  Each
    panel has its own colour range and arrow key: the similarity takes out most of it."""
    plt = require_matplotlib()
    X, Y, d, b = deformation_field(report, strip)
    h = float(report["figures"]["geometry"]["height"])
    rest, _ = remove_similarity(X, Y, h, d)
    fig, axes = plt.subplots(1, 2, figsize=(12, 7.5), dpi=DPI)
    out: dict[str, Any] = {}
    panels = (("as estimated", d, "raw"), ("less each model's best-fitting similarity: what "
                                            "survives the adjustment", rest, "survives"))
    for ax, (label, D, key_name) in zip(axes, panels):
        lim = float(np.abs(D[:, 2]).max()) or 1.0
        cs = ax.contourf(X, Y, D[:, 2].reshape(X.shape), levels=15, cmap=CMAP, vmin=-lim, vmax=lim)
        fig.colorbar(cs, ax=ax, shrink=0.8).set_label("dZ (mm)")
        plen = float(np.hypot(D[:, 0], D[:, 1]).max()) or 1.0
        qv = ax.quiver(X, Y, D[:, 0].reshape(X.shape), D[:, 1].reshape(X.shape), angles="xy",
                       scale_units="xy", scale=plen / (0.08 * b))
        key = float(f"{plen:.1g}")
        ax.quiverkey(qv, 0.62, -0.085, key, f"{key:g} mm (X, Y)", labelpos="E",
                     coordinates="axes", fontproperties={"size": 8})
        ax.plot([0, b], [0, 0], "k^", markersize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("model X along the base (m)")
        ax.set_ylabel("model Y (m)")
        rms = lim * float(np.sqrt(np.mean((D[:, 2] / lim) ** 2)))  # scaled: no overflow
        ax.set_title(f"{label}\nRMS dZ {rms:.1f} mm, |dZ| up to {lim:.1f} mm", fontsize=9)
        out[key_name] = {"max_dz_mm": lim, "max_dxy_mm": plen, "rms_dz_mm": rms}
    where = "block-wide parameters" if strip is None else f"strip {strip}"
    fig.suptitle(_title(report, f"Deformation of one model, {where}; each panel its own scale"),
                 fontsize=11)
    fig.subplots_adjust(left=0.07, right=0.97, top=0.86, bottom=0.1, wspace=0.25)
    return fig, {"max_dz_mm": out["raw"]["max_dz_mm"], "max_dxy_mm": out["raw"]["max_dxy_mm"],
                 "survives": out["survives"]}


def parameters(report: dict[str, Any]) -> Drawing:
    """Each parameter per strip with its error bar, beside the block-wide value.

    Strips are in report order along x (labels thinned to at most :data:`MAX_TICK_LABELS`).
    A parameter that only the strips estimate (e.g. ``pa13`` where the block separates pa1 and
    pa3) says so in its panel: the strip set and the block set differ."""
    plt = require_matplotlib()
    blk = SolutionRecord.from_dict(report["block"])
    sols = {sid: SolutionRecord.from_dict(sol) for sid, sol in report["strips"].items()}
    names = blk.unknowns
    for sol in sols.values():  # strips may tie rows that the block separates
        names += [n for n in sol.unknowns if n not in names]
    strips = list(sols)
    many = len(strips) > 30
    ncol = 3
    nrow = max(1, int(np.ceil(len(names) / ncol)))
    fig, axes = plt.subplots(nrow, ncol, figsize=(11, 2.6 * nrow + 0.8), dpi=DPI, squeeze=False)
    drawn = {}
    step = max(1, int(np.ceil(len(strips) / MAX_TICK_LABELS)))
    block_set = set(blk.unknowns)
    same = np.array([set(sols[st].unknowns) == block_set for st in strips], dtype=bool)
    pad = max(0.6, 0.02 * len(strips))
    for ax, n in zip(axes.ravel(), names):
        k, unit = unit_scale(n, report)
        vals = [sols[st].parameter(n) for st in strips]
        xs = np.array([i for i, v in enumerate(vals) if v is not None and v.value is not None],
                      dtype=int)
        ys = np.array([parameter_value(sols[strips[i]], n) * k for i in xs], dtype=float)
        es = np.array([(getattr(vals[i], "sigma", None) or 0) * k for i in xs], dtype=float)
        for sel, filled, label in ((same[xs], True, "strip, same set as the block (sd)"),
                                   (~same[xs], False, "strip, another parameter set (sd)")):
            if not sel.any():
                continue
            face = "C0" if filled else "white"
            if many:  # one collection of bars and one of dots: fast and readable at 200 strips
                ax.vlines(xs[sel], ys[sel] - es[sel], ys[sel] + es[sel], color="C0", linewidth=0.6,
                          alpha=0.7)
                ax.plot(xs[sel], ys[sel], "o", color="C0", markerfacecolor=face, markersize=3,
                        label=label)
            else:
                ax.errorbar(xs[sel], ys[sel], yerr=es[sel], fmt="o", color="C0", capsize=3,
                            markersize=5, markerfacecolor=face, label=label)
        bp = blk.parameter(n)
        if bp is not None and bp.value is not None:
            bv, bs = bp.value * k, (bp.sigma or 0) * k
            ax.axhline(bv, color="C3", label="block-wide")
            ax.axhspan(bv - bs, bv + bs, color="C3", alpha=0.15)
            ax.set_title(f"{n} ({unit})", fontsize=9)
        else:
            ax.set_title(f"{n} ({unit}): strip set only, not in the block set", fontsize=9,
                         color="C3")
        ax.set_ylabel(f"{n} ({unit})", fontsize=8)
        ticks = list(range(0, len(strips), step))
        ax.set_xticks(ticks)
        ax.set_xticklabels([strips[i] for i in ticks], rotation=90 if len(strips) > 6 else 0,
                           fontsize=7)
        ax.set_xlim(-pad, len(strips) - 1 + pad)
        ax.set_xlabel(f"strip ({len(xs)} of {len(strips)} estimate it)", fontsize=8)
        drawn[n] = len(xs)
    if names:
        handles: dict[str, Any] = {}
        for ax in axes.ravel()[:len(names)]:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                handles.setdefault(lab, h)
        fig.legend(list(handles.values()), list(handles), loc="lower right", fontsize=8,
                   frameon=False, ncol=3)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    fig.suptitle(_title(report, "Parameters per strip (dots, error bars: sd) and block-wide (red "
                                "line, band: sd)"), fontsize=11)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    return fig, {"parameters": drawn, "other_set": int((~same).sum())}


def correlations(report: dict[str, Any]) -> Drawing:
    """The block-wide correlation matrix, numbers in white on dark cells."""
    plt = require_matplotlib()
    c = report["block"]["correlations"]
    names, C = c["names"], np.asarray(c["matrix"], dtype=float)
    fig, ax = plt.subplots(figsize=(6.5, 5.5), dpi=DPI)
    im = ax.imshow(C if C.size else np.zeros((1, 1)), cmap=CMAP, vmin=-1, vmax=1)
    fig.colorbar(im, ax=ax, shrink=0.8).set_label("correlation coefficient (dimensionless, -1 to 1)")
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=90, fontsize=8)
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names, fontsize=8)
    ax.set_xlabel("parameter")
    ax.set_ylabel("parameter")
    dark = 0
    for i in range(len(names)):
        for j in range(len(names)):
            r, g, b, _ = im.cmap(im.norm(C[i, j]))
            lum = 0.2126 * r + 0.7152 * g + 0.0722 * b  # the colour with more contrast
            white = (1.05 / (lum + 0.05)) > ((lum + 0.05) / 0.05)
            dark += white
            ax.text(j, i, f"{round(C[i, j], 2) + 0.0:.2f}", ha="center", va="center", fontsize=7,
                    color="white" if white else "black")
    ax.set_title(_title(report, "Correlations of the block-wide parameters"), fontsize=10)
    fig.tight_layout()
    return fig, {"size": len(names), "white_labels": int(dark)}


def check_points(report: dict[str, Any], kind: str = "check") -> Drawing:
    """Check-point errors (control-point residuals, ``kind="control"``) before and after the
    correction and re-adjustment (rigorous method): plan views with the planimetric error as an
    arrow and the height error as colour, on the same scales before and after, beside
    histograms of the X, Y, Z errors."""
    plt = require_matplotlib()
    adj = report["adjustment"]
    if kind == "check":
        before = adj["before"]["check_points"]["errors"]
        after = adj["after"]["check_points"]["errors"]
    else:
        before = adj["before"].get("control_residuals") or {}
        after = adj["after"].get("control_residuals") or {}
    pos = adj["after"].get("positions") or {}
    names = sorted(set(before) & set(after))
    placed = [n for n in names if n in pos]

    def mm(d: dict[str, Any], ns: list[str]) -> np.ndarray:
        return np.array([[np.nan if v is None else 1000 * v for v in d[n]] for n in ns],
                        dtype=float).reshape(-1, 3)

    B, A = mm(before, names), mm(after, names)
    Bp, Ap = mm(before, placed), mm(after, placed)
    P = np.array([pos[n] for n in placed], dtype=float).reshape(-1, 2)
    tall = bool(P.size) and np.ptp(P[:, 1]) > np.ptp(P[:, 0])
    fig = plt.figure(figsize=(13, 8), dpi=DPI)
    if tall:  # plan views side by side, histograms in a third column
        grid = fig.add_gridspec(6, 3, width_ratios=[1.2, 1.2, 1])
        plan_cells = [grid[:, 0], grid[:, 1]]
    else:  # a long block: plan views one above the other
        grid = fig.add_gridspec(6, 2, width_ratios=[2.2, 1])
        column = grid[:, 0].subgridspec(2, 1, hspace=0.45)  # room for the lower title
        plan_cells = [column[0], column[1]]
    hist_cells = [grid[2 * i:2 * i + 2, -1] for i in range(3)]
    what = "error" if kind == "check" else "residual"
    both = np.vstack([Bp, Ap]) if Bp.size else np.zeros((1, 3))
    zl = float(np.nanpercentile(np.abs(both[:, 2]), 98)) if Bp.size else 1.0
    zl = zl if np.isfinite(zl) and zl > 0 else 1.0
    cells = 0
    x0, y0 = ((np.floor(P[:, 0].min() / 1000) * 1000, np.floor(P[:, 1].min() / 1000) * 1000)
              if P.size else (0.0, 0.0))
    keys = []
    # one arrow scale for before and after (they are compared by eye)
    plen = float(np.nanpercentile(np.hypot(both[:, 0], both[:, 1]), 90)) if Bp.size else 1.0
    plen = plen if np.isfinite(plen) and plen > 0 else 1.0
    for col, (label, E) in enumerate((("before", Bp), ("after", Ap))):
        ax = fig.add_subplot(plan_cells[col])
        if P.size:
            gx, gy, E, cells = grid_means(P[:, 0], P[:, 1], E, 400)
            key = float(f"{plen:.1g}")
            keys.append(key)
            ax.plot(P[:, 0] - x0, P[:, 1] - y0, ".", color="0.6", markersize=1)
            ax.scatter(gx - x0, gy - y0, s=12, c=np.nan_to_num(E[:, 2]), cmap=CMAP, vmin=-zl,
                       vmax=zl, linewidths=0)  # Z also where there is no planimetric arrow
            q = ax.quiver(gx - x0, gy - y0, np.nan_to_num(E[:, 0]), np.nan_to_num(E[:, 1]),
                          np.nan_to_num(E[:, 2]), cmap=CMAP, clim=(-zl, zl), angles="uv",
                          scale_units="inches", scale=plen / ARROW_INCHES, width=0.003,
                          edgecolor="0.3", linewidth=0.3)
            ax.quiverkey(q, 0.62, 1.03, key, f"{key:g} mm (X, Y)", labelpos="E",
                         coordinates="axes", fontproperties={"size": 9})
        to_scale = _plan_aspect(ax, P[:, 0], P[:, 1]) if P.size else True
        ax.set_xlabel(f"X - {x0:.0f} (m)" + ("" if to_scale else ", X and Y not to one scale"))
        ax.set_ylabel(f"Y - {y0:.0f} (m)")
        ax.set_title(f"{label} correction", fontsize=10, loc="left")
    if P.size:
        cax = fig.add_axes((0.1, 0.075, 0.45, 0.018))
        cb = fig.colorbar(q, cax=cax, orientation="horizontal")
        cb.set_label(f"Z {what} (mm): colour of the dots and arrows")
    for i, k in enumerate("XYZ"):
        ax = fig.add_subplot(hist_cells[i])
        vals = np.concatenate([B[:, i], A[:, i]])
        vals = vals[np.isfinite(vals)]
        if vals.size:
            lo, hi = np.percentile(vals, [0.5, 99.5])
            edges = np.linspace(lo, hi if hi > lo else lo + 1, 31)
            ax.hist(np.clip(B[:, i], edges[0], edges[-1]), bins=edges, color="0.75", label="before")
            ax.hist(np.clip(A[:, i], edges[0], edges[-1]), bins=edges, histtype="step", color="C0",
                    linewidth=1.6, label="after")
        ax.set_xlabel(f"{k} {what} (mm)")
        ax.set_ylabel("points (count)")
        _integer_counts(ax)
        if i == 0:
            ax.legend(fontsize=8, frameon=False)
    points = "check points" if kind == "check" else "control points (empty: not controlled)"
    mean = f"; arrows: mean of the points in each of {cells} cells" if cells else ""
    fig.suptitle(_title(report, f"{what.capitalize()}s at {len(names)} {points}, before and "
                                f"after correction and re-adjustment{mean}"), fontsize=11)
    fig.subplots_adjust(left=0.08, right=0.97, top=0.88, bottom=0.18, hspace=1.2, wspace=0.3)
    return fig, {"points": len(names), "placed": len(placed), "scale_mm": keys, "cells": cells}
