"""Result objects: frozen dataclasses with named, unit-bearing fields and a ``summary()``.

``to_dict()`` gives the JSON report (angles in rad, p in um, lengths in m); the printed summary is
rendered from that mapping (:mod:`postcal.report.text`), so both always say the same thing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # the adjustment (and scipy.sparse) is imported only where it runs
    from ..adjustment.adjust import Observations, Reduced, State
    from ..adjustment.control_tests import ControlTests
from ..core.block import Block
from ..core.records import (
    Blunder,
    ComponentsRecord,
    GlobalTest,
    Reliability,
    SolverRecord,
)
from ..core.records import ParameterResult as ParameterResult  # re-exported (postcal.ParameterResult)
from ..stats.congruency import FTest
from ..stats.normals import Estimate
from .text import render_adjustment, render_solution, render_text

HISTOGRAM_BINS = 40  # fixed bins of the junction histograms in the report
MAX_REPORT_PAIRS = 5_000  # tie pairs kept (every k-th) for the vector figures


def _xyz(v: np.ndarray) -> tuple[float, float, float]:
    """X, Y, Z of a 3-vector as floats."""
    return float(v[0]), float(v[1]), float(v[2])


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


def _hist_cell(before: np.ndarray, after: np.ndarray, pred: np.ndarray, edges: np.ndarray) -> dict[str, Any]:
    return {"before": _hist(before, edges), "after": _hist(after, edges),
            "predicted_mean": float(f"{pred.mean():.6g}") if pred.size else None}


def junction_histograms(j: dict[str, Any]) -> dict[str, Any]:
    """Junction quantities (one value per tie triplet) as histograms with fixed bins.

    The bins (:data:`HISTOGRAM_BINS`, the same for before and after and for every strip) span
    the 0.5 to 99.5 percentiles of the block's values before and after; values outside are
    counted in the end bins.  Per quantity: the counts before and after and the mean value the
    parameters predict, block-wide and per strip.

    Parameters
    ----------
    j : dict
        ``figures.junctions`` as computed by the pipeline (lists of values per triplet, m), or
        already in this form (returned unchanged).

    Returns
    -------
    dict
        ``{"form": "histograms", "bins": {q: edges}, "block": {...}, "strips": {...},
        "triplets": n, "unit": "m"}``.
    """
    if j.get("form") == "histograms":
        return j
    strips = np.asarray(j["strip"], dtype=object)
    # each triplet's strip as an integer code in the order of first appearance (one pass)
    import pandas as pd

    codes, uniques = pd.factorize(strips)
    codes = codes.astype(np.intp)
    ids = [str(u) for u in uniques]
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
        for i, s in enumerate(ids):
            mean = float(f"{sums[i] / sizes[i]:.6g}") if sizes[i] and pred.size else None
            out["strips"][s][q] = {"before": hb[i], "after": ha[i], "predicted_mean": mean}
    return out


def compact_figures(fig: dict[str, Any] | None) -> dict[str, Any] | None:
    """The figure data of a report, compact: junction histograms with fixed bins and at most
    :data:`MAX_REPORT_PAIRS` tie pairs (every k-th) rounded to 1 cm in position and 0.01 mm
    in discrepancy.  A mapping already compact is returned unchanged.

    Parameters
    ----------
    fig : dict or None
        ``SolveResult.figures``.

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


@dataclass(frozen=True)
class Solution:
    """A least-squares solution of one group of tie pairs (a strip or the block)."""

    label: str  # "block" or the strip id
    estimate: Estimate | None  # None when nothing is estimable
    parameters: tuple[ParameterResult, ...]
    sigma0: float | None  # a posteriori sd of unit weight (None without redundancy)
    dof: int  # degrees of freedom (observations - determined directions)
    n_obs: int  # scalar observations (3 per tie pair)
    n_pairs: int  # tie pairs
    rms_before: tuple[float, float, float]  # discrepancy RMS in X, Y, Z before correction, m
    rms_after: tuple[float, float, float]  # the same after correction (residuals), m
    strips: tuple[str, ...] = ()  # strips whose pairs entered
    message: str = ""  # why there is no estimate
    global_test: GlobalTest | None = None  # chi-square test of sigma0 against the a priori sd (=1)

    def parameter(self, name: str) -> ParameterResult:
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(name)

    @property
    def values(self) -> dict[str, float]:
        """Estimated values by name (rad, um)."""
        return {p.name: p.value for p in self.parameters
                if p.status.has_value and p.value is not None}  # has_value: always a value

    def correlations(self) -> tuple[tuple[str, ...], np.ndarray]:
        """Names and correlation matrix of the estimated (named) parameters."""
        est = self.estimate
        if est is None:
            return (), np.zeros((0, 0))
        if est.estimable.all():  # the rule: no subset to take
            Q, names = est.cofactor, est.param.names
        else:
            keep = np.flatnonzero(est.estimable)
            Q = est.cofactor[np.ix_(keep, keep)]
            names = tuple(est.param.names[i] for i in keep)
        s = np.sqrt(np.diag(Q))
        return names, Q / np.outer(s, s)

    def to_dict(self) -> dict[str, Any]:
        names, C = self.correlations()
        out: dict[str, Any] = {
            "parameters": {p.name: p.to_dict() for p in self.parameters},
            "sigma0": self.sigma0, "dof": self.dof, "observations": self.n_obs,
            "tie_pairs": self.n_pairs,
            "rms_before": dict(zip("xyz", self.rms_before)),
            "rms_after": dict(zip("xyz", self.rms_after)),
            "correlations": {"names": list(names), "matrix": np.round(C, 6).tolist()},
        }
        if self.estimate is not None:
            out["estimability"] = {
                "rank": self.estimate.rank,
                "relative_singular_values": [float(f"{v:.4g}") for v in self.estimate.singular_values],
            }
        if self.global_test is not None:
            out["global_test"] = self.global_test.to_dict()
        if self.strips:
            out["strips"] = list(self.strips)
        if self.message:
            out["message"] = self.message
        return out

    def summary(self) -> str:
        return render_solution(self.label, self.to_dict(), "mgon")


@dataclass(frozen=True)
class Congruency:
    """F tests of one common parameter set against strip-wise sets (same-strip pairs)."""

    parameters: tuple[str, ...]  # the common set tested
    tested: tuple[str, ...]  # strips in the test
    excluded: dict[str, str]  # strips left out, with the reason
    overall: FTest  # all strips share one set
    per_strip: dict[str, FTest]  # each strip against the rest (sharing one set)
    rejected: tuple[str, ...]  # strips rejected, round by round, least congruent first
    final: FTest  # overall test of the strips that remain
    used: tuple[str, ...]  # strips whose pairs enter the block-wide solution
    # the multiple-test control of the per-strip tests: procedure, alpha, what it controls, rounds
    control: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"parameters": list(self.parameters), "strips_tested": list(self.tested),
                "excluded": dict(self.excluded), "overall": self.overall.to_dict(),
                "strips": {k: v.to_dict() for k, v in self.per_strip.items()},
                "rejected": list(self.rejected), "final": self.final.to_dict(),
                "strips_used": list(self.used), "multiple_testing": dict(self.control)}


@dataclass(frozen=True)
class SolveResult:
    """Everything ``postcal solve`` found for one block."""

    method: str  # "direct"
    source: str  # block file
    counts: dict[str, int]  # rows, models, strips, points, pairs ...
    p_nodes: dict[str, object]  # x_node (mm), y_nodes (mm)
    strips: dict[str, Solution]
    congruency: Congruency | None
    block: Solution
    correct_with: str  # "block" or "strip"
    corrections: np.ndarray = field(repr=False)  # (n, 3) correction added to every row, m
    config: dict[str, Any] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    blunders: tuple[Blunder, ...] = ()  # tie pairs rejected by data snooping, in order of rejection
    reliability: Reliability | None = None  # redundancy numbers and minimal detectable blunders (block-wide)
    adjustment_before: AdjustResult | None = None  # rigorous: plain adjustment of the input
    adjustment_after: AdjustResult | None = None  # rigorous: adjustment of the corrected block
    figures: dict[str, Any] | None = None  # data for the figures of postcal report (see pipeline.figure_data)
    # per solution ("block", strip ids, "congruency"): the estimated sd (None: sd given)
    variance_components: dict[str, ComponentsRecord] | None = None
    notes: tuple[str, ...] = ()  # which method ran and why, what control would add
    flights: dict[str, Any] | None = None  # per strip: first and last photo, photos, azimuth (deg)
    solver: SolverRecord | None = None  # rigorous: how the reduced model systems were solved
    control_tests: ControlTests | None = None  # the data snooping of the control (rigorous)
    unconverged: tuple[str, ...] = ()  # adjustments that did not converge (written on request)

    def to_dict(self, figures: bool = True) -> dict[str, Any]:
        """The JSON report; ``figures`` False leaves out the figure data (``figures`` null: what
        the printed summary needs, without binning every junction of the block)."""
        return {
            "postcal_report": 1, "method": self.method, "source": self.source,
            "counts": dict(self.counts), "p_field": self.p_nodes,
            "block": self.block.to_dict(),
            "strips": {k: v.to_dict() for k, v in self.strips.items()},
            "congruency": self.congruency.to_dict() if self.congruency else None,
            "discrepancies": {"rms_before": dict(zip("xyz", self.block.rms_before)),
                              "rms_after": dict(zip("xyz", self.block.rms_after)),
                              "unit": "m"},
            "correction": {"parameters": self.correct_with,
                           "max_abs": dict(zip("xyz", np.abs(self.corrections).max(axis=0)
                                               .tolist()))},
            "blunders": [b.to_dict() for b in self.blunders],
            "reliability": None if self.reliability is None else self.reliability.to_dict(),
            "figures": compact_figures(self.figures) if figures else None,
            "variance_components": None if self.variance_components is None else
            {k: v.to_dict() for k, v in self.variance_components.items()},
            "config": self.config, "warnings": list(self.warnings), "notes": list(self.notes),
            "flights": self.flights,
            "solver": None if self.solver is None else self.solver.to_dict(),
            "control_tests": self._control_tests(),
            "unconverged": list(self.unconverged),
            **self._adjustments(),
        }

    def _control_tests(self) -> dict[str, Any] | None:
        """The control test, the rejected points with their error after the re-adjustment."""
        t, after = self.control_tests, self.adjustment_after
        if t is None:
            return None
        return (t if after is None else t.with_errors(after.point_ids, after.points)).to_dict()

    def _adjustments(self) -> dict[str, Any]:
        if self.adjustment_before is None or self.adjustment_after is None:
            return {}  # the direct method (the rigorous one gives both)
        before, after = self.adjustment_before.to_dict(), self.adjustment_after.to_dict()
        keep = ("datum", "iterations", "converged", "sigma0", "dof", "observations", "counts",
                "residual_rms", "check_points", "control_residuals", "positions", "control_tests")
        return {"adjustment": {"before": {k: before[k] for k in keep},
                               "after": {k: after[k] for k in keep}},
                "check_points": {"rmse_before": before["check_points"]["rmse"],
                                 "rmse_after": after["check_points"]["rmse"],
                                 "count": after["check_points"]["count"]}}

    def summary(self, full: bool | None = None) -> str:
        """The printed summary: full for small blocks, compact above ``report.COMPACT_STRIPS``
        strips unless ``full``."""
        return render_text(self.to_dict(figures=False), full)


@dataclass(frozen=True)
class AdjustResult:
    """An independent-model block adjustment (``postcal adjust``, or inside the rigorous method)."""

    source: str  # block file
    datum: str  # "control", or "free" (first model held fixed, control not used)
    iterations: int
    converged: bool
    sigma0: float | None  # a posteriori sd of unit weight (model coordinates: config.adjustment sd)
    dof: int  # observations - unknowns
    n_obs: int  # scalar observations (model coordinates and controlled coordinates)
    counts: dict[str, int]  # models, points, rows used, control and check points
    transformed: np.ndarray = field(repr=False)  # (n, 3) every row moved by its model's similarity, m
    residuals: np.ndarray = field(repr=False)  # (n, 3) X_P - S_k(x) per row, m (NaN: row not adjusted)
    point_ids: np.ndarray = field(repr=False)  # (P,) every point of the block
    points: np.ndarray = field(repr=False)  # (P, 3) adjusted coordinates, m
    n_models: np.ndarray = field(repr=False)  # (P,) models holding the point
    control_residuals: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # X - X_ref, m
    check_errors: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # X - X_ref, m
    control_tests: ControlTests | None = None  # the data snooping of the control (postcal adjust)

    @classmethod
    def build(cls, block: Block, obs: Observations, state: State, red: Reduced, iterations: int,
              converged: bool, ctrl: dict[int, tuple[np.ndarray, np.ndarray]],
              check: dict[int, np.ndarray]) -> AdjustResult:
        from ..adjustment.adjust import transformed_rows

        placed = transformed_rows(block, obs, state)
        res = np.full((block.kind.size, 3), np.nan)
        X = state.X + obs.centre
        res[obs.rows] = X[obs.point] - placed[obs.rows]
        P = block.point_ids.size
        cnt = np.bincount(block.row_point, minlength=P)
        points: np.ndarray = np.column_stack([np.bincount(block.row_point, placed[:, i], P) for i in range(3)])
        points /= np.maximum(cnt, 1)[:, None]
        points[obs.point_ids] = X
        dof = red.normals.n_obs
        s0 = float(np.sqrt(max(red.normals.lPl, 0.0) / dof)) if dof > 0 else None
        ctrl_res = {str(block.point_ids[p]): _xyz(np.where(np.isnan(sd), np.nan, points[p] - xyz))
                    for p, (xyz, sd) in ctrl.items()} if obs.datum == "control" else {}
        errors = {str(block.point_ids[p]): _xyz(points[p] - xyz) for p, xyz in check.items()}
        counts = {"models": obs.n_models, "points": int(obs.point_ids.size),
                  "rows": int(obs.rows.size), "control_points": len(ctrl),
                  "check_points": len(check)}
        return cls(block.source, obs.datum, iterations, converged, s0, dof,
                   dof + 7 * obs.n_models + 3 * int(obs.point_ids.size), counts, placed, res,
                   block.point_ids, points, cnt, ctrl_res, errors)

    @property
    def check_rmse(self) -> tuple[float, float, float] | None:
        """RMSE of the check points in X, Y, Z (m), None without check points."""
        if not self.check_errors:
            return None
        e = np.array(list(self.check_errors.values()))
        return _xyz(np.sqrt(np.mean(e * e, axis=0)))

    def to_dict(self) -> dict[str, Any]:
        rmse = self.check_rmse
        used = self.residuals[np.isfinite(self.residuals[:, 0])]
        return {
            "postcal_report": 1, "method": "adjust", "source": self.source, "datum": self.datum,
            "iterations": self.iterations, "converged": self.converged, "sigma0": self.sigma0,
            "dof": self.dof, "observations": self.n_obs, "counts": dict(self.counts),
            "residual_rms": dict(zip("xyz", np.sqrt(np.mean(used * used, axis=0)).tolist()))
            if used.size else None,
            "check_points": {"rmse": dict(zip("xyz", rmse)) if rmse else None,
                             "count": len(self.check_errors),
                             "errors": {k: list(v) for k, v in self.check_errors.items()}},
            "control_residuals": {k: [None if np.isnan(x) else x for x in v]
                                  for k, v in self.control_residuals.items()},
            "positions": self._positions(),
            "control_tests": None if self.control_tests is None else
            self.control_tests.with_errors(self.point_ids, self.points).to_dict(),
        }

    def _positions(self) -> dict[str, list[float]]:
        """Adjusted x, y of the control and check points (for the residual plots)."""
        index = {p: i for i, p in enumerate(self.point_ids)}
        names = list(self.check_errors) + list(self.control_residuals)
        return {n: np.round(self.points[index[n], :2], 3).tolist() for n in names if n in index}

    def summary(self) -> str:
        return render_adjustment(self.to_dict())
