"""The data every figure of ``postcal report`` needs, in one place.

:func:`figure_data` takes them from the result of a solve (its tie pairs, their discrepancies
before and after, the model geometry), after the fit; :func:`compact_figures` makes them compact
for report.json (junction histograms with fixed bins, a sample of the tie pairs;
:func:`report_figures` both); the rest computes, from the JSON report alone, what a figure draws
(:func:`report_junctions`, :func:`grid_means`, :func:`deformation_field`).  No drawing here
(:mod:`postcal.report.plots`), no matplotlib.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..core.block import Block
from ..core.design import junctions, model_jacobian
from ..core.parameters import base_names, parameterisation
from ..results.records import SolutionRecord
from ..results.solve_result import SolveResult

HISTOGRAM_BINS = 40  # fixed bins of the junction histograms in the report
MAX_REPORT_PAIRS = 5_000  # tie pairs kept (every k-th) for the vector figures


def _bin_index(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The bin of each value in fixed bins; values outside go to the end bins."""
    idx: np.ndarray = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, edges.size - 2)
    return idx


def _pack(counts: np.ndarray) -> list[int]:
    """Counts of fixed bins without their leading and trailing zeros: ``[first bin, count, ...]``."""
    nz = np.flatnonzero(counts)
    if nz.size == 0:
        return [0]
    rest: list[int] = counts[nz[0]:nz[-1] + 1].tolist()
    return [int(nz[0])] + rest


def _hist(values: np.ndarray, edges: np.ndarray) -> list[int]:
    """Counts in fixed bins (values outside in the end bins), packed by :func:`_pack`."""
    if values.size == 0:
        return [0]
    return _pack(np.bincount(_bin_index(values, edges), minlength=edges.size - 1))


def unpack_hist(packed: list[int], n_bins: int) -> np.ndarray:
    """The counts of all ``n_bins`` bins from :func:`_hist`'s ``[first, counts...]``."""
    out = np.zeros(n_bins, dtype=int)
    if len(packed) > 1:
        out[packed[0]:packed[0] + len(packed) - 1] = packed[1:]
    return out


def _grouped_hists(values: np.ndarray, codes: np.ndarray, n_groups: int,
                   edges: np.ndarray) -> list[list[int]]:
    """:func:`_hist` of each group at once (``codes``: the group of each value): one bincount
    over (group, bin), O(values + groups x bins) whatever the number of groups."""
    nb = edges.size - 1
    flat = codes * nb + _bin_index(values, edges)
    counts = np.bincount(flat, minlength=n_groups * nb).reshape(n_groups, nb)
    return [_pack(row) for row in counts]


def _rms(values: np.ndarray) -> float | None:
    """RMS to 6 significant digits (None without values)."""
    return float(f"{np.sqrt(np.mean(values * values)):.6g}") if values.size else None


def _hist_cell(before: np.ndarray, after: np.ndarray, pred: np.ndarray, edges: np.ndarray) -> dict[str, Any]:
    return {"before": _hist(before, edges), "after": _hist(after, edges),
            "predicted_mean": float(f"{pred.mean():.6g}") if pred.size else None,
            "rms_before": _rms(before), "rms_after": _rms(after)}


def _grouped_rms(values: np.ndarray, codes: np.ndarray, sizes: np.ndarray) -> list[float | None]:
    """:func:`_rms` of each group at once."""
    ss = np.bincount(codes, weights=values * values, minlength=sizes.size) if values.size else \
        np.zeros(sizes.size)
    return [float(f"{np.sqrt(ss[i] / sizes[i]):.6g}") if sizes[i] and values.size else None
            for i in range(sizes.size)]


def junction_histograms(j: dict[str, Any]) -> dict[str, Any]:
    """Junction quantities (one value per tie triplet) as histograms with fixed bins.

    The bins (:data:`HISTOGRAM_BINS`, the same for before and after and for every strip) span
    the 0.5 to 99.5 percentiles of the block's values before and after; values outside are
    counted in the end bins.  Per quantity: the counts before and after and the mean value the
    parameters predict, block-wide and per strip.

    Parameters
    ----------
    j : dict
        ``figures.junctions`` as computed by :func:`figure_data` (lists of values per triplet, m), or
        already in this form (returned unchanged).

    Returns
    -------
    dict
        ``{"form": "histograms", "bins": {q: edges}, "block": {...}, "strips": {...},
        "triplets": n, "unit": "m"}``.
    """
    if j.get("form") == "histograms":
        return j
    strips = np.asarray(j["strip"])
    # each triplet's strip as an integer code in the order of first appearance: the sorted
    # distinct ids (np.unique), ranked by where each first appears
    distinct, first, inverse = np.unique(strips, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty(order.size, dtype=np.intp)
    rank[order] = np.arange(order.size)
    codes = rank[inverse.reshape(-1)]
    ids = [str(u) for u in distinct[order]]
    n = len(ids)
    sizes = np.bincount(codes, minlength=n)
    out: dict[str, Any] = {"form": "histograms", "bins": {}, "block": {},
                           "strips": {s: {"triplets": int(sizes[i])} for i, s in enumerate(ids)},
                           "triplets": int(strips.size), "unit": j.get("unit", "m")}
    for q in j["before"]:
        before = np.asarray(j["before"][q], dtype=float)
        after = np.asarray(j["after"][q], dtype=float)
        pred = np.asarray(j["predicted"][q], dtype=float)
        both = np.concatenate([before, after])
        if both.size:
            lo, hi = np.percentile(both, [0.5, 99.5])
        else:
            lo, hi = -1e-3, 1e-3
        if not hi > lo:
            lo, hi = lo - 1e-3, hi + 1e-3
        edges = np.linspace(lo, hi, HISTOGRAM_BINS + 1)
        out["bins"][q] = [float(f"{e:.6g}") for e in edges]
        edges = np.asarray(out["bins"][q])

        out["block"][q] = _hist_cell(before, after, pred, edges)
        hb = _grouped_hists(before, codes, n, edges)
        ha = _grouped_hists(after, codes, n, edges)
        sums = np.bincount(codes, weights=pred, minlength=n) if pred.size else np.zeros(n)
        rb, ra = _grouped_rms(before, codes, sizes), _grouped_rms(after, codes, sizes)
        for i, s in enumerate(ids):
            mean = float(f"{sums[i] / sizes[i]:.6g}") if sizes[i] and pred.size else None
            out["strips"][s][q] = {"before": hb[i], "after": ha[i], "predicted_mean": mean,
                                   "rms_before": rb[i], "rms_after": ra[i]}
    return out


def compact_figures(fig: dict[str, Any] | None) -> dict[str, Any] | None:
    """The figure data of a report, compact: junction histograms with fixed bins and at most
    :data:`MAX_REPORT_PAIRS` tie pairs (every k-th) rounded to 1 cm in position and 0.01 mm
    in discrepancy.  A mapping already compact is returned unchanged.

    Parameters
    ----------
    fig : dict or None
        The figure data of :func:`figure_data`.

    Returns
    -------
    dict or None
        The mapping stored under ``figures`` in report.json.
    """
    if not fig:
        return fig
    out = dict(fig)
    if "junctions" in fig:
        out["junctions"] = junction_histograms(fig["junctions"])
    p = fig.get("pairs")
    if p and len(p["x"]) > MAX_REPORT_PAIRS or (p and not p.get("compact")):
        k = max(1, int(np.ceil(len(p["x"]) / MAX_REPORT_PAIRS)))
        V = {w: np.asarray(p[w], dtype=float).reshape(-1, 3)[::k] for w in ("before", "after")}
        out["pairs"] = {"x": np.round(np.asarray(p["x"])[::k], 2).tolist(),
                        "y": np.round(np.asarray(p["y"])[::k], 2).tolist(),
                        "strip": list(p["strip"][::k]),
                        "before": np.round(V["before"], 5).tolist(),
                        "after": np.round(V["after"], 5).tolist(),
                        "total": p["total"], "every": p["every"] * k, "unit": p.get("unit", "m"),
                        "compact": True}
    return out


MAX_FIGURE_PAIRS = 20_000
JUNCTION_QUANTITIES = ("DZ3-DZ1", "DX1-DX3", "DY3-DY1", "DY2")


def report_figures(block: Block, result: SolveResult) -> dict[str, Any]:
    """The figure data of report.json: :func:`compact_figures` of :func:`figure_data`."""
    out = compact_figures(figure_data(block, result))
    assert out is not None  # figure_data always gives the three parts
    return out


def figure_data(block: Block, result: SolveResult) -> dict[str, Any]:
    """What the figures of ``postcal report`` need, so that they can be drawn from the JSON
    report alone: the paper's junction quantities (model frame of the earlier model) before and
    after the correction and as predicted by the parameters, a sample of the tie-pair
    discrepancies with their positions, and a nominal model geometry (m, mm), from the
    ``result`` of a solve of ``block`` (its tie pairs with their discrepancies before and after
    the correction, a row per pair in m, and the model geometry)."""
    geom, pairs = result.geometry, result.tie_pairs
    D, after = result.discrepancies, result.discrepancies_after
    j = junctions(block, geom, pairs)
    Ra = geom.R[j.model_a]

    def quantities(V: np.ndarray, minus: np.ndarray | None = None) -> dict[str, list[float]]:
        """The junction quantities of the discrepancies V (of V - ``minus``: only the rows
        of the junctions formed)."""
        top, mid, bot = (np.einsum("nji,nj->ni", Ra, V[k] if minus is None else V[k] - minus[k])
                         for k in (j.top, j.middle, j.bottom))
        vals = {"DZ3-DZ1": bot[:, 2] - top[:, 2], "DX1-DX3": top[:, 0] - bot[:, 0],
                "DY3-DY1": bot[:, 1] - top[:, 1], "DY2": mid[:, 1]}
        return {k: np.round(v, 5) for k, v in vals.items()}  # arrays: binned in the report

    step = max(1, int(np.ceil(D.shape[0] / MAX_FIGURE_PAIRS)))
    sample = np.arange(0, D.shape[0], step)
    pos = (block.xyz[pairs.row_a[sample]] + block.xyz[pairs.row_b[sample]]) / 2
    active = geom.active
    m = block.row_model
    return {
        "geometry": {"base": float(np.median(geom.base)),
                     "height": float(np.median(geom.h[active])) if active.any() else None,
                     "focal_length": geom.focal_length, "x_node": geom.x_node,
                     "y_nodes": geom.y_nodes.tolist(), "unit": "m, mm"},
        "junctions": {"strip": block.strip_ids.astype(str)[j.strip],
                      "before": quantities(D), "after": quantities(after),
                      "predicted": quantities(D, after), "unit": "m"},
        "pairs": {"x": np.round(pos[:, 0], 2).tolist(), "y": np.round(pos[:, 1], 2).tolist(),
                  "strip": block.strip_ids.astype(str)[block.model_strip[m[pairs.row_a[sample]]]].tolist(),
                  "before": np.round(D[sample], 5).tolist(), "after": np.round(after[sample], 5).tolist(),
                  "total": int(D.shape[0]), "every": step, "unit": "m"},
    }


MAX_EQUAL_ASPECT = 4.0  # a plan view keeps X and Y to one scale up to this length/width ratio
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
    shown = float(np.clip(h / w, 1 / MAX_EQUAL_ASPECT, MAX_EQUAL_ASPECT))  # as drawn (plots.plan_aspect)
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


def base_values(sol: SolutionRecord, rows: int) -> np.ndarray:
    """The base parameters (every row) of a solution's unknowns, rad and um."""
    names = sol.unknowns
    if not names:
        return np.zeros(len(base_names(rows)))
    T = parameterisation(names, rows).T
    values: np.ndarray = T @ np.array([parameter_value(sol, n) for n in names])
    return values


def parameter_value(sol: SolutionRecord, name: str) -> float:
    """The value of a parameter the solution has (0 where it has none)."""
    p = sol.parameter(name)
    return 0.0 if p is None or p.value is None else p.value


def report_junctions(report: dict[str, Any]) -> dict[str, Any]:
    """The junction histograms of a report (:func:`junction_histograms` of its figure data)."""
    return junction_histograms(report["figures"]["junctions"])


def remove_similarity(X: np.ndarray, Y: np.ndarray, h: float, d: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The deformation ``d`` (n x 3, mm) of the model points (X, Y, h) (m) less the similarity
    that fits it best (least squares over the points): what survives a block adjustment, which
    gives every model a similarity of its own.

    The similarity, linearised about the centroid c: d ~ t + w x (q - c) + l (q - c) with the
    shift t (mm), the small rotation w (mm/m) and the scale l (mm/m): 7 unknowns, determined by
    points that span a plane.

    Returns
    -------
    rest, p
        The deformation that survives (n x 3, mm) and the similarity (t, w, l: 7,).
    """
    q = np.column_stack([np.ravel(X), np.ravel(Y), np.full(np.size(X), h)])
    q = q - q.mean(axis=0)
    n = q.shape[0]
    A = np.zeros((n, 3, 7))
    A[:, :, :3] = np.eye(3)
    x, y, z = q.T
    # w x q = (wy z - wz y, wz x - wx z, wx y - wy x)
    A[:, 0, 4], A[:, 0, 5] = z, -y
    A[:, 1, 3], A[:, 1, 5] = -z, x
    A[:, 2, 3], A[:, 2, 4] = y, -x
    A[:, :, 6] = q
    A2 = A.reshape(3 * n, 7)
    p, *_ = np.linalg.lstsq(A2, d.ravel(), rcond=None)
    rest: np.ndarray = d - (A2 @ p).reshape(n, 3)
    return rest, p


def deformation_field(report: dict[str, Any], strip: str | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The estimated deformation of one model (flat, nominal geometry) on a 25 x 25 grid over
    the model area, from the block-wide parameters or those of ``strip``.

    Returns
    -------
    X, Y, d, base
        Grid coordinates (m, model frame, 25 x 25), the deformation dX, dY, dZ at each grid
        point (625 x 3, mm) and the model base (m).
    """
    g = report["figures"]["geometry"]
    rows = report["config"]["p_field"]["rows"]
    u = base_values(SolutionRecord.from_dict(report["block"] if strip is None
                                             else report["strips"][strip]), rows)
    b, h, f = g["base"], g["height"], g["focal_length"]
    half = 1.15 * max(abs(v) for v in g["y_nodes"]) * abs(h) / f
    X, Y = np.meshgrid(np.linspace(-0.1 * b, 1.1 * b, 25), np.linspace(-half, half, 25))
    q = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, h)])
    mL, nL, mR = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2], (q[:, 0] - b) / q[:, 2]
    J = model_jacobian(mL, nL, mR, nL, q[:, 2], np.full(X.size, b), f, g["x_node"],
                       np.asarray(g["y_nodes"]), report["config"]["model"]["y_convention"])
    d = 1000 * (J @ u)
    return X, Y, d, b
