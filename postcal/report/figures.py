"""Figures and the HTML page of ``postcal report``, drawn from the JSON report alone.

matplotlib is an optional dependency (extra ``plot``); :func:`require_matplotlib`
says how to get it.  Every plotting function takes the report mapping and returns the figure and
the numbers it drew (so that tests can check the figure against its data).
"""

from __future__ import annotations

import base64
import contextlib
import functools
import html
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from ..core.design import model_jacobian
from ..core.parameters import RO_NAMES, base_names, parameterisation
from ..core.records import Blunder, GlobalTest, SolutionRecord
from ..errors import ComputationError, InputError
from ..io.atomic import atomic_write
from .text import (
    decimals,
    display_scale,
    plural,
    ratio,
    render_text,
    solutions,
    strip_flags,
    strip_table,
    uncorrected,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure as MplFigure

    Drawing = tuple[MplFigure, dict[str, Any]]  # a figure and the numbers it draws

CMAP = "RdBu_r"  # one diverging colour map for every signed quantity
DPI = 100
MAX_STRIP_FIGURES = 6  # per-strip figures by default: the worst flagged strips only
MAX_TICK_LABELS = 25  # strip labels on an axis at most
QUANTITIES = ("DZ3-DZ1", "DX1-DX3", "DY3-DY1", "DY2")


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


MAX_EQUAL_ASPECT = 4.0  # a plan view keeps X and Y to one scale up to this length/width ratio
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


MAX_ARROWS = 600  # more points than this: arrows of cell means on a grid


def grid_means(x: np.ndarray, y: np.ndarray, V: np.ndarray, max_cells: int = MAX_ARROWS
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Mean vectors on a grid of at most ``max_cells`` cells (shaped like the block) when there
    are more points than that; else the points themselves.

    Returns
    -------
    x, y, V, n_cells
        Cell centres (mean position of the points in a cell), mean vectors (NaN ignored) and the
        number of cells (0: no aggregation).
    """
    if x.size <= max_cells:
        return x, y, V, 0
    w, h = max(float(np.ptp(x)), 1.0), max(float(np.ptp(y)), 1.0)
    shown = float(np.clip(h / w, 1 / MAX_EQUAL_ASPECT, MAX_EQUAL_ASPECT))  # as drawn (_plan_aspect)
    nx = int(np.clip(np.sqrt(max_cells / shown), 1, max_cells))
    ny = max(1, max_cells // nx)
    ix = np.minimum(((x - x.min()) / w * nx).astype(int), nx - 1)
    iy = np.minimum(((y - y.min()) / h * ny).astype(int), ny - 1)
    cell = iy * nx + ix
    used, inv = np.unique(cell, return_inverse=True)
    cnt = np.bincount(inv)
    mx = np.bincount(inv, x) / cnt
    my = np.bincount(inv, y) / cnt
    out = np.empty((used.size, V.shape[1]))
    for k in range(V.shape[1]):
        ok = np.isfinite(V[:, k])
        n = np.bincount(inv[ok], minlength=used.size)
        out[:, k] = np.where(n > 0, np.bincount(inv[ok], V[ok, k], minlength=used.size)
                             / np.maximum(n, 1), np.nan)
    return mx, my, out, int(used.size)


def _integer_counts(ax: Any, axis: str = "y") -> None:
    from matplotlib.ticker import MaxNLocator

    (ax.yaxis if axis == "y" else ax.xaxis).set_major_locator(MaxNLocator(integer=True))


def _unit_scale(name: str, report: dict[str, Any]) -> tuple[float, str]:
    """Display factor and unit of a parameter (the summary's: angle unit of the report, um)."""
    return display_scale("rad" if name in RO_NAMES else "um", report["config"]["display"]["angle_unit"])


def _junctions(report: dict[str, Any]) -> dict[str, Any]:
    from .results import junction_histograms  # lazy: keeps postcal report light (no scipy)

    return junction_histograms(report["figures"]["junctions"])


def histograms(report: dict[str, Any], strip: str | None = None) -> Drawing:
    """DZ3-DZ1, DX1-DX3, DY3-DY1, DY2 before and after the correction (mm), with the mean
    value the parameters predict marked; one count per tie triplet, fixed bins."""
    from .results import unpack_hist  # lazy: keeps postcal report light (no scipy)

    plt = require_matplotlib()
    j = _junctions(report)
    cell = j["block"] if strip is None else j["strips"].get(str(strip), {})
    n_trip = j["triplets"] if strip is None else int(cell.get("triplets", 0))
    fig, axes = plt.subplots(2, 2, figsize=(9, 6.5), dpi=DPI)
    counts = {}
    for ax, q in zip(axes.ravel(), QUANTITIES):
        edges = 1000 * np.asarray(j["bins"][q])
        n = edges.size - 1
        c = cell.get(q, {"before": [0], "after": [0], "predicted_mean": None})
        hb, ha = unpack_hist(c["before"], n), unpack_hist(c["after"], n)
        ax.stairs(hb, edges, fill=True, color="0.75", label="before")
        ax.stairs(ha, edges, color="C0", linewidth=1.8, label="after")
        if c.get("predicted_mean") is not None:
            pm = 1000 * c["predicted_mean"]
            ax.axvline(pm, color="C3", linestyle="--", label=f"predicted mean {pm:.0f} mm")
        ax.set_xlabel(f"{q} (mm)")
        ax.set_ylabel("tie triplets (count)")
        _integer_counts(ax)
        ax.legend(fontsize=8, loc="upper right", framealpha=0.85, edgecolor="none")
        counts[q] = {"before": int(hb.sum()), "after": int(ha.sum())}
    where = "block" if strip is None else f"strip {strip}"
    fig.suptitle(_title(report, f"Junction discrepancies, {where} ({n_trip} tie triplets; end bins "
                                "hold the values outside)"), fontsize=11)
    fig.subplots_adjust(left=0.08, right=0.98, top=0.88, bottom=0.09, hspace=0.32, wspace=0.22)
    return fig, {"counts": counts, "triplets": n_trip}


def vectors(report: dict[str, Any], which: str) -> Drawing:
    """Tie-pair discrepancies over the block: planimetric arrows, height as colour (mm).

    Each figure has its own arrow scale (the 90th percentile arrow is 4 % of the block) and
    its own colour range, given in the key: after the correction the discrepancies are small
    and would vanish at the scale of before."""
    plt = require_matplotlib()
    p = report["figures"]["pairs"]
    x, y = np.asarray(p["x"], dtype=float), np.asarray(p["y"], dtype=float)
    V = 1000 * np.asarray(p[which], dtype=float).reshape(-1, 3)
    n_drawn = x.size
    x, y, V, cells = grid_means(x, y, V)
    x0, y0 = (np.floor(x.min() / 1000) * 1000, np.floor(y.min() / 1000) * 1000) if x.size else (0, 0)
    zlim = float(np.percentile(np.abs(V[:, 2]), 98)) if x.size else 1.0
    zlim = zlim or 1.0
    plen = float(np.percentile(np.hypot(V[:, 0], V[:, 1]), 90)) if x.size else 1.0
    plen = plen or 1.0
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
                                "own arrow scale"), fontsize=10, loc="left")
    fig.tight_layout()
    return fig, {"arrows": int(n_drawn), "drawn": int(x.size), "cells": cells, "scale_mm": key,
                 "dz_limit_mm": zlim}


def _base_values(sol: SolutionRecord, rows: int) -> np.ndarray:
    """The base parameters (every row) of a solution's unknowns, rad and um."""
    names = sol.unknowns
    if not names:
        return np.zeros(len(base_names(rows)))
    T = parameterisation(names, rows).T
    values: np.ndarray = T @ np.array([_value(sol, n) for n in names])
    return values


def _value(sol: SolutionRecord, name: str) -> float:
    """The value of a parameter the solution has (0 where it has none)."""
    p = sol.parameter(name)
    return 0.0 if p is None or p.value is None else p.value


def deformation(report: dict[str, Any], strip: str | None = None) -> Drawing:
    """The estimated deformation of one model (flat, nominal geometry) over the model area:
    X, Y arrows and Z contours, in mm."""
    plt = require_matplotlib()
    g = report["figures"]["geometry"]
    rows = report["config"]["p_field"]["rows"]
    u = _base_values(SolutionRecord.from_dict(report["block"] if strip is None
                                              else report["strips"][strip]), rows)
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
    ax.quiverkey(qv, 0.74, -0.085, key, f"{key:g} mm (X, Y)", labelpos="E", coordinates="axes",
                 fontproperties={"size": 8})
    ax.plot([0, b], [0, 0], "k^", markersize=9)
    ax.set_aspect("equal")
    ax.set_xlabel("model X along the base (m)")
    ax.set_ylabel("model Y (m)")
    where = "block-wide parameters" if strip is None else f"strip {strip}"
    ax.set_title(_title(report, f"Deformation of one model, {where}"), fontsize=10)
    fig.subplots_adjust(left=0.13, right=0.97, top=0.92, bottom=0.09)
    return fig, {"max_dz_mm": float(np.abs(d[:, 2]).max()), "max_dxy_mm": plen}


def parameters(report: dict[str, Any]) -> Drawing:
    """Each parameter per strip with its error bar, beside the block-wide value.

    Strips are in report order along x (labels thinned to at most :data:`MAX_TICK_LABELS`).
    A parameter that only the strips estimate (e.g. ``pa13`` where the block separates pa1 and
    pa3) says so in its panel: the strip set and the block set differ."""
    plt = require_matplotlib()
    blk = SolutionRecord.from_dict(report["block"])
    sols = solutions(report)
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
        k, unit = _unit_scale(n, report)
        vals = [sols[st].parameter(n) for st in strips]
        xs = np.array([i for i, v in enumerate(vals) if v is not None and v.value is not None],
                      dtype=int)
        ys = np.array([_value(sols[strips[i]], n) * k for i in xs], dtype=float)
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
    for col, (label, E) in enumerate((("before", Bp), ("after", Ap))):
        ax = fig.add_subplot(plan_cells[col])
        if P.size:
            gx, gy, E, cells = grid_means(P[:, 0], P[:, 1], E, 400)
            plen = float(np.nanpercentile(np.hypot(E[:, 0], E[:, 1]), 90))
            plen = plen if np.isfinite(plen) and plen > 0 else 1.0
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


def render(report: dict[str, Any], out_dir: str | Path, per_strip: bool | None = None,
           progress: Callable[[int, int, str], None] | None = None) -> list[Figure]:
    """The figures of a report as PNG files in ``out_dir``.

    Parameters
    ----------
    report : dict
        A solve report mapping.
    out_dir : str or Path
        An existing folder.
    per_strip : bool or None
        True: the per-strip figures of every strip; None (default): only of the strips that fail
        a test, the worst :data:`MAX_STRIP_FIGURES`; False: none.
    progress : callable or None
        Called with (done, total, name) after each figure.

    Returns
    -------
    list of Figure
    """
    plt = require_matplotlib()
    out = Path(out_dir)
    if per_strip:
        strips = list(report["strips"])
    elif per_strip is None:
        strips = list(strip_flags(report))[:MAX_STRIP_FIGURES]
    else:
        strips = []
    jobs: list[tuple[str, str, Callable[[], Drawing]]]
    jobs = [("histograms_block.png", "Junction discrepancies, block", lambda: histograms(report))]
    jobs += [("vectors_before.png", "Discrepancies before correction", lambda: vectors(report, "before")),
             ("vectors_after.png", "Discrepancies after correction", lambda: vectors(report, "after")),
             ("deformation_block.png", "Deformation of one model, block-wide",
              lambda: deformation(report)),
             ("parameters.png", "Parameters per strip and block-wide", lambda: parameters(report)),
             ("correlations.png", "Correlations", lambda: correlations(report))]
    if "adjustment" in report and report["adjustment"]["before"]["check_points"]["errors"]:
        jobs.append(("check_points.png", "Check-point errors", lambda: check_points(report)))
    if "adjustment" in report and report["adjustment"]["after"].get("control_residuals"):
        jobs.append(("control_points.png", "Control-point residuals",
                     lambda: check_points(report, "control")))
    names = strip_file_names(list(report["strips"]))
    for s in strips:
        jobs.append((f"histograms_strip_{names[s]}.png", f"Junction discrepancies, strip {s}",
                     functools.partial(histograms, report, s)))
        if SolutionRecord.from_dict(report["strips"][s]).unknowns:
            jobs.append((f"deformation_strip_{names[s]}.png", f"Deformation of one model, strip {s}",
                         functools.partial(deformation, report, s)))
    global _JOBS
    _JOBS = [(out / name, make) for name, _, make in jobs]
    figures = []
    try:
        for i, data in enumerate(_map_jobs(len(jobs))):
            name, caption, _ = jobs[i]
            figures.append(Figure(name, caption, data))
            if progress is not None:
                progress(i + 1, len(jobs), name)
    finally:
        _JOBS = []
    plt.close("all")
    return figures


_JOBS: list[tuple[Path, Callable[[], Drawing]]] = []  # (path, make) of the figures being rendered (forked workers)
PARALLEL_FROM = 8  # figures; fewer are drawn in this process


def _draw(i: int) -> dict[str, Any]:
    """Draw figure ``i`` of :data:`_JOBS` into its PNG; the numbers it drew."""
    plt = require_matplotlib()
    path, make = _JOBS[i]
    fig, data = make()
    atomic_write(path, lambda h: fig.savefig(h, format="png", dpi=DPI))
    plt.close(fig)
    return data


def _map_jobs(n: int) -> Iterator[dict[str, Any]]:
    """The figures in order, drawn by two forked workers when there are many and the machine
    has two cores (the PNG bytes do not depend on it), else here.

    Only a process with a single thread forks: a fork copies the locks other threads hold, and
    a child that needs one of them waits for ever (seen in the test suite, where earlier tests
    leave threads behind); ``postcal report`` itself runs one thread."""
    import os
    import threading

    workers = min(2, os.cpu_count() or 1)
    if n < PARALLEL_FROM or workers < 2 or not hasattr(os, "fork") or threading.active_count() > 1:
        yield from map(_draw, range(n))
        return
    yield from _forked(n, workers)


def _forked(n: int, workers: int) -> Iterator[dict[str, Any]]:
    """:func:`_draw` of 0 .. n-1 in ``workers`` forked processes, results in order.

    Not multiprocessing's Pool: its end sent SIGTERM to the workers, which had inherited the
    output plan's SIGTERM handler (a Python function, run only between bytecodes); a worker
    that had just looped back to wait for a task got the signal before it blocked on the
    task queue's semaphore (held for ever by the terminating parent), so the handler never ran,
    the worker never ended, and the parent waited for it for ever (about 1 run in 50).  Here
    each worker restores the default signal actions, takes one figure index at a time over a
    pipe and sends back its numbers; the parent gives out the next index as a result comes in,
    and at the end (or on an error) ends the workers by SIGKILL, which cannot be held off, and
    reaps them.  The workers are registered with :func:`postcal.io.atomic.track_child`, so that
    a SIGTERM or SIGINT of the parent ends them too.
    """
    import os
    import pickle
    import select
    import signal

    from ..io.atomic import track_child

    procs: list[tuple[int, int, int]] = []  # (pid, task pipe, result pipe) of each worker
    try:
        for _ in range(workers):
            task_r, task_w = os.pipe()
            result_r, result_w = os.pipe()
            pid = os.fork()
            if pid == 0:  # the worker: never returns
                code = 0
                try:
                    for s in (signal.SIGTERM, signal.SIGINT):
                        signal.signal(s, signal.SIG_DFL)
                    for fd in [task_w, result_r] + [f for _, a, b in procs for f in (a, b)]:
                        os.close(fd)
                    _serve(task_r, result_w, pickle)
                except BaseException:
                    code = 1
                finally:
                    os._exit(code)
            track_child(pid)
            procs.append((pid, task_w, result_r))
            os.close(task_r)
            os.close(result_w)
        nxt = 0
        for _, task_w, _ in procs[:n]:
            _send(task_w, nxt.to_bytes(4, "little"))
            nxt += 1
        done: dict[int, dict[str, Any]] = {}
        yielded = 0
        owner = {r: w for _, w, r in procs}
        while yielded < n:
            ready, _, _ = select.select(list(owner), [], [])
            for r in ready:
                kind, i, value = pickle.loads(_receive(r))
                if kind == "error":
                    raise value
                done[i] = value
                if nxt < n:
                    _send(owner[r], nxt.to_bytes(4, "little"))
                    nxt += 1
            while yielded in done:
                yield done.pop(yielded)
                yielded += 1
    finally:
        for pid, task_w, result_r in procs:
            for fd in (task_w, result_r):
                with contextlib.suppress(OSError):
                    os.close(fd)
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)
            track_child(pid, alive=False)


def _serve(task_r: int, result_w: int, pickle: ModuleType) -> None:
    """A figure worker: draw each index received, send back (kind, index, numbers or error)."""
    while True:
        head = _read_exactly(task_r, 4)
        if head is None:
            return
        i = int.from_bytes(head, "little")
        try:
            reply = pickle.dumps(("ok", i, _draw(i)))
        except Exception as exc:  # the parent raises it (an OSError of the write is mapped)
            try:
                reply = pickle.dumps(("error", i, exc))
            except Exception:
                reply = pickle.dumps(("error", i, RuntimeError(f"{type(exc).__name__}: {exc}")))
        _send(result_w, len(reply).to_bytes(8, "little") + reply)


def _send(fd: int, data: bytes) -> None:
    import os

    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _read_exactly(fd: int, size: int) -> bytes | None:
    """``size`` bytes from a pipe; None at its end before the first byte."""
    import os

    parts: list[bytes] = []
    got = 0
    while got < size:
        chunk = os.read(fd, size - got)
        if not chunk:
            if got:
                raise EOFError("a figure worker's pipe ended inside a message")
            return None
        parts.append(chunk)
        got += len(chunk)
    return b"".join(parts)


def _receive(fd: int) -> bytes:
    """One message of a figure worker (length first); a worker that died is an error."""
    head = _read_exactly(fd, 8)
    body = None if head is None else _read_exactly(fd, int.from_bytes(head, "little"))
    if body is None:
        raise ComputationError("a figure worker ended before it sent its figure")
    return body


def strip_file_names(strips: list[str]) -> dict[str, str]:
    """The part of a per-strip figure's file name for each strip id: unique and safe.

    The id itself when it is plain ASCII (letters, digits, ``-``, ``_``, at most 40 characters)
    and no other id has it in any case (case-insensitive file systems); otherwise a slug of
    the id and the first 8 hexadecimal digits of its SHA-256, so that ``A/B``, ``A_B`` and
    ``A B`` draw three files (``A_B``, ``A_B-<hash>``, ``A_B-<hash>``).
    """
    import hashlib

    out: dict[str, str] = {}
    used: set[str] = set()
    slugs = [_slug(s) for s in strips]
    plain = {s: slug == str(s) and 0 < len(slug) <= 40 for s, slug in zip(strips, slugs)}
    folded = [str(s).lower() for s in strips if plain[s]]
    plain = {s: p and folded.count(str(s).lower()) == 1 for s, p in plain.items()}  # S1 and s1
    for s in strips:  # the plain ids first: they keep their names whatever the order
        if plain[s]:
            out[s] = str(s)
            used.add(str(s).lower())
    for s, slug in zip(strips, slugs):
        if s in out:
            continue
        name = f"{slug[:40]}-{hashlib.sha256(str(s).encode('utf-8')).hexdigest()[:8]}"
        k = 2
        while name.lower() in used:  # a plain id that happens to look like a hashed name
            name = f"{name}-{k}"
            k += 1
        used.add(name.lower())
        out[s] = name
    return out


def _slug(s: str) -> str:
    return "".join(c if c.isascii() and (c.isalnum() or c in "-_") else "_" for c in str(s))


def _section_links(text: str, sections: set[str]) -> str:
    """Escaped text whose ``[[Name]]`` become links to the page's section of that name (to the
    text summary when the page has none)."""
    import re

    def link(m: re.Match[str]) -> str:
        key = m.group(1).lower().replace(" ", "-")
        target = key if key in sections else "summary"
        return f'<a href="#{target}">{m.group(1)}</a>'

    return re.sub(r"\[\[([A-Za-z ]+)\]\]", link, html.escape(text))


def _headline(report: dict[str, Any]) -> list[tuple[str, str]]:
    """The results a reader looks for first: sigma0, global test, check-point RMSE."""
    blk = report["block"]
    rows = [("sigma0 a posteriori, block", f"{ratio(blk['sigma0'])} with {blk['dof']} degrees of "
                                           "freedom")]
    g = None if blk.get("global_test") is None else GlobalTest.from_dict(blk["global_test"])
    if g is not None and not g.applicable:
        rows.append(("global test", f"not applicable ({g.reason})"))
    elif g is not None:
        rows.append(("global test", f"{'passed' if g.passed else 'FAILED'}: chi2 "
                                    f"{g.statistic:.1f}, p = {g.p_value:.2g}, alpha {g.alpha}"))
    cp = report.get("check_points")
    if cp and cp.get("rmse_after"):
        b, a = cp["rmse_before"], cp["rmse_after"]
        rows.append((f"check-point RMSE before / after (mm), {cp['count']} points",
                     "  ".join(f"{k.upper()} {1000 * b[k]:.1f} / {1000 * a[k]:.1f}" for k in "xyz")))
    rb, ra = blk["rms_before"], blk["rms_after"]
    rows.append(("discrepancy RMS before / after (mm)",
                 "  ".join(f"{k.upper()} {1000 * rb[k]:.1f} / {1000 * ra[k]:.1f}" for k in "xyz")))
    c = report["counts"]
    rows.append(("block", f"{plural(c['strips'], 'strip')}, {plural(c['models'], 'model')}, "
                          f"{plural(c['points'], 'point')}"))
    flags = strip_flags(report)
    rows.append(("strips that fail a test", f"{len(flags)} of {len(report['strips'])}"))
    rows.append(("tie pairs rejected as blunders", str(len(report.get("blunders") or []))))
    if left := uncorrected(report):
        rows.append(("corrected file", left + " (column correction_flag)"))
    return rows


def html_page(report: dict[str, Any], figures: list[Figure], folder: str | Path) -> str:
    """One self-contained page: the headline results, the parameter table (value, sd with the
    sd's decimals, t, significance), the strips that fail a test, the blunders, the warnings
    (linked to their sections), every figure embedded, and the full text summary."""
    folder = Path(folder)
    esc = html.escape
    unit_a = report["config"]["display"]["angle_unit"]
    head = "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in _headline(report))
    rows = []
    for p in SolutionRecord.from_dict(report["block"]).parameters:
        k, unit = _unit_scale(p.name, report)
        sd = None if p.sigma is None else p.sigma * k
        d = decimals(sd)
        v = "-" if p.value is None else f"{p.value * k:.{d}f}"
        s = "-" if sd is None else f"{sd:.{d}f}"
        t = "-" if p.t_value is None else f"{p.t_value:.1f}"
        sig = "-" if p.significant is None else "yes" if p.significant else "no"
        rows.append(f"<tr><td>{esc(p.name)}</td><td class=n>{v}</td><td class=n>{s}</td>"
                    f"<td class=n>{t}</td><td>{sig}</td><td>{unit}</td>"
                    f"<td>{esc(p.status.value)}</td><td>{esc(p.note)}</td></tr>")
    flags = strip_flags(report)
    strips = ("<pre class=scroll>" + esc("\n".join(strip_table(report, unit_a, list(flags), flags))) + "</pre>"
              + "<p>fails: F the congruency test, chi2 the strip's global test</p><pre class=scroll>"
              + esc("\n".join(f"{s}: {w}" for s, w in flags.items())) + "</pre>"
              if flags else "<p>none</p>")
    found = sorted((Blunder.from_dict(b) for b in report.get("blunders") or []),
                   key=lambda b: -b.normalised_residual)
    brows = "".join(
        f"<tr><td>{esc(b.point)}</td><td>{esc(' / '.join(b.models))}</td>"
        f"<td class=n>{b.normalised_residual:.1f}</td>"
        + "".join(f"<td class=n>{1000 * v:.1f}</td>" for v in b.residual)
        + f"<td>{esc(b.found_in)}</td></tr>" for b in found[:50])
    blunders = (f"<p>{len(found)} tie pairs rejected" + (", the worst 50 shown" if len(found) > 50
                                                          else "") + "</p>"
                + ("<table><tr><th>point</th><th>models</th><th>|w|</th><th>x (mm)</th>"
                   f"<th>y (mm)</th><th>z (mm)</th><th>found in</th></tr>{brows}</table>"
                   if found else ""))
    sections = {"result", "parameters", "strips", "blunders", "warnings", "figures", "summary"}
    warn = "".join(f"<li>{_section_links(w, sections)}</li>" for w in report["warnings"]) \
        or "<li>none</li>"
    figs = []
    for f in figures:
        data = base64.b64encode((folder / f.name).read_bytes()).decode("ascii")
        figs.append(f'<figure><img alt="{esc(f.caption)}" src="data:image/png;base64,{data}">'
                    f"<figcaption>{esc(f.caption)}</figcaption></figure>")
    n_strips = len(report["strips"])
    shown = sum(f.name.startswith("histograms_strip_") for f in figures)
    strip_note = (f"<p>Per-strip figures of {shown} of {n_strips} strips (those that fail a test, "
                  "worst first; <code>postcal report --per-strip</code> draws every strip).</p>"
                  if shown < n_strips else "")
    title = f"postcal: {block_label(report)} ({report['method']} method)"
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
<h2 id="warnings">Warnings</h2><ul>{warn}</ul>
<h2 id="strips">Strips that fail a test</h2>
{strips}
<h2 id="blunders">Blunders</h2>
{blunders}
<h2 id="figures">Figures</h2>
{strip_note}
{''.join(figs)}
<h2 id="summary">Summary</h2><pre>{esc(render_text(report, full=True))}</pre>
</body></html>
"""


def write_report(report: dict[str, Any], out_dir: str | Path, per_strip: bool | None = None,
                 progress: Callable[[int, int, str], None] | None = None
                 ) -> tuple[Path, list[Figure]]:
    """Figures and report.html in ``out_dir`` (created); see :func:`render`."""
    out = Path(out_dir)
    if not report.get("figures"):
        raise InputError("the report holds no figure data (it was written by an older postcal); "
                         "solve the block again")
    out.mkdir(parents=True, exist_ok=True)
    figures = render(report, out, per_strip, progress)
    page = html_page(report, figures, out)
    def write(h: IO[bytes]) -> None:
        h.write(page.encode("utf-8"))

    atomic_write(out / "report.html", write)
    return out / "report.html", figures

def png_size(data: bytes) -> tuple[int, int]:
    """Width and height of a PNG from its IHDR chunk (ValueError if it is not a PNG)."""
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        raise ValueError("not a PNG file")
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


__all__ = ["render", "write_report", "html_page", "png_size", "block_label", "histograms", "vectors",
           "deformation", "parameters", "correlations", "check_points"]
