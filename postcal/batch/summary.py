"""The summary of a batch: one row per block from its report (:func:`summary_of`), the table
in display units written to summary.csv (:func:`summary_table`), and the printed summary
(:func:`format_summary`), at most 100 characters a line.
"""

from __future__ import annotations

import textwrap
from typing import Any

import numpy as np
import pandas as pd

from ..config import ANGLE_UNITS
from ..core.parameters import RO_NAMES, unit_of
from ..errors import printable
from ..report.text import decimals
from ..results.records import Status, parameters_from_dict

WIDTH = 100  # of the printed summary


def summary_of(report: dict[str, Any]) -> dict[str, Any]:
    """The summary columns of one block from its report (raw units: rad, um, m).

    Parameters
    ----------
    report : dict
        A block's report (``report.json``).

    Returns
    -------
    dict
        models, tie_pairs, sigma0, rms_{x,y,z}_{before,after} (m) and every estimated
        parameter (not derived) as ``name`` and ``name_sd``.
    """
    blk = report["block"]
    out: dict[str, Any] = {"models": report["counts"]["models"], "tie_pairs": blk["tie_pairs"],
                           "sigma0": blk["sigma0"]}
    for when in ("before", "after"):
        for k in "xyz":
            out[f"rms_{k}_{when}"] = report["discrepancies"][f"rms_{when}"][k]
    combined = []
    for p in parameters_from_dict(blk["parameters"]):
        if p.status.is_unknown:
            out[p.name] = p.value
            out[f"{p.name}_sd"] = p.sigma
        if p.status is Status.COMBINED:
            combined.append(p.name)
    out["combined"] = " ".join(combined)
    return out



RMS = [f"rms_{k}_{when}" for when in ("before", "after") for k in "xyz"]
_P_ORDER = ("pa", "pb", "pd", "ps")


def _param_order(name: str) -> tuple[Any, ...]:
    if name in RO_NAMES:
        return (0, RO_NAMES.index(name), "")
    kind = _P_ORDER.index(name[:2]) if name[:2] in _P_ORDER else len(_P_ORDER)
    return (1 + kind, 0, name[2:])


# summary.csv takes the one rule (postcal.report.text.decimals) without its upper limit, so that
# a sigma0, an RMS or an sd below 1e-5 keeps its significant digits, and 6 decimals without an sd
def _decimals_sig(x: float, digits: int) -> int:
    """Decimals that leave ``digits`` significant digits of x (the one rule, without a limit)."""
    return decimals(abs(x), digits, missing=digits, most=None)


def _decimals_at_least(x: float, least: int) -> int:
    """Decimals of a sigma0 (``least`` 3) or an RMS in mm (1) in summary.csv and the printed
    table alike: at least ``least``, more where 3 significant digits need them (the table
    prints the digits the file has: 1.597, not 1.60 printed 1.600)."""
    return max(least, _decimals_sig(x, 3)) if x is not None and np.isfinite(x) else least


def _decimals_sd(sd: float) -> int:
    """Decimals of a value with standard deviation ``sd``: two significant digits of the sd, 6
    without one (the one rule; the batch table has no upper limit, so that values below 1e-5
    keep their digits)."""
    return decimals(sd, missing=6, most=None)


def _round(x: Any, decimals: int) -> float:
    return round(float(x), decimals) if x is not None and np.isfinite(float(x)) else np.nan


def summary_table(rows: list[dict[str, Any]], angle_unit: str = "mgon") -> pd.DataFrame:
    """One row per block in display units with unit-bearing column names, values rounded to
    their precision.

    Parameters
    ----------
    rows : list of dict
        Rows of :func:`run_one` or :func:`up_to_date` (raw units).
    angle_unit : str
        Unit of the orientation parameters (a key of :data:`postcal.config.ANGLE_UNITS`).

    Returns
    -------
    pandas.DataFrame
        block, status, models, tie_pairs, sigma0 (3 decimals, or 3 significant digits where
        they need more), rms_{x,y,z}_{before,after}_mm (1 decimal, or 3 significant digits),
        every estimated parameter as ``<name>_<unit>`` and ``<name>_sd_<unit>`` (two
        significant digits of the sd), combined (the names of the estimates that absorb
        parameters held at 0, space-separated), message, seconds (0.01 s).
    """
    scale_angle = ANGLE_UNITS[angle_unit]
    params = sorted({k for r in rows for k in r if k + "_sd" in r}, key=_param_order)
    out = []
    for r in rows:
        # a name (and a message naming a file) with bytes that are not UTF-8, escaped: the
        # table is text, written as UTF-8
        o: dict[str, Any] = {"block": printable(str(r["block"])), "status": r["status"]}
        o["models"] = r.get("models", pd.NA)
        o["tie_pairs"] = r.get("tie_pairs", pd.NA)
        s0 = r.get("sigma0", np.nan)
        o["sigma0"] = _round(s0, _decimals_at_least(s0, 3))
        for c in RMS:
            mm = 1000.0 * r.get(c, np.nan) if r.get(c) is not None else np.nan
            o[f"{c}_mm"] = _round(mm, _decimals_at_least(mm, 1))
        for name in params:
            unit = angle_unit if unit_of(name) == "rad" else unit_of(name)
            scale = scale_angle if unit_of(name) == "rad" else 1.0
            v, sd = r.get(name), r.get(name + "_sd")
            v = np.nan if v is None else v * scale
            sd = np.nan if sd is None else sd * scale
            d = _decimals_sd(sd)
            o[f"{name}_{unit}"] = _round(v, d)
            o[f"{name}_sd_{unit}"] = _round(sd, d)
        o["combined"] = r.get("combined", "")
        o["message"] = printable(str(r.get("message", "")))
        sec = r.get("seconds", np.nan)
        o["seconds"] = _round(sec, 2)
        out.append(o)
    table: pd.DataFrame = pd.DataFrame(out)
    for c in ("models", "tie_pairs"):
        table[c] = table[c].astype("Int64")
    return table


def _param_columns(table: pd.DataFrame) -> list[tuple[str, str, str]]:
    """(name, value column, sd column) of the parameters in a summary table."""
    out = []
    for c in table.columns:
        if "_sd_" in c:
            name, unit = c.split("_sd_", 1)
            out.append((f"{name} {unit}", f"{name}_{unit}", c))
    return out


def _cell(v: Any, decimals: int) -> str:
    return f"{v:.{decimals}f}" if v is not None and not pd.isna(v) else "-"


def format_summary(table: pd.DataFrame, width: int = WIDTH) -> str:
    """The printed summary, at most ``width`` characters a line.

    Panels of columns, each starting with the block name: first status, models, tie pairs,
    sigma0, RMS z before and after (mm) and seconds, then every estimated parameter as
    ``value +- sd`` in its display unit, as many as fit beside each other; failures with their
    message below.

    Parameters
    ----------
    table : pandas.DataFrame
        From :func:`summary_table`.
    width : int
        Largest line length.

    Returns
    -------
    str
        The text (no trailing newline).
    """
    names = [str(b) if len(str(b)) <= 24 else str(b)[:23] + "~" for b in table["block"]]
    name_w = max([5] + [len(n) for n in names]) + 2
    fixed: list[tuple[str, list[str]]] = [
        ("status", [str(s) for s in table["status"]]),
        ("models", [_cell(v, 0) for v in table["models"]]),
        ("pairs", [_cell(v, 0) for v in table["tie_pairs"]]),
        ("sigma0", [_cell(v, _decimals_at_least(v, 3)) for v in table["sigma0"]]),
        ("RMS z mm", [_cell(v, _decimals_at_least(v, 1)) for v in table["rms_z_before_mm"]]),
        ("after", [_cell(v, _decimals_at_least(v, 1)) for v in table["rms_z_after_mm"]]),
        ("s", [_cell(v, 2) for v in table["seconds"]]),
    ]
    params = []
    combined = [set(str(c).split()) if isinstance(c, str) else set()
                for c in table.get("combined", pd.Series([""] * len(table)))]
    for head, vc, sc in _param_columns(table):
        cells = []
        name = head.split(" ")[0]
        for v, sd, comb in zip(table[vc], table[sc], combined):
            if pd.isna(v):
                cells.append("-")
            else:
                d = _decimals_sd(sd if not pd.isna(sd) else np.nan)
                cells.append(f"{'~' if name in comb else ''}{v:.{d}f} +- {_cell(sd, d)}")
        params.append((head, cells))
    columns = [(h, c, max(len(h), *(len(x) for x in c)) + 2) for h, c in fixed + params]
    panels: list[list[tuple[str, list[str], int]]] = [[]]
    used = name_w
    for col in columns:
        if panels[-1] and used + col[2] > width:
            panels.append([])
            used = name_w
        panels[-1].append(col)
        used += col[2]
    lines: list[str] = []
    for k, panel in enumerate(panels):
        if k:
            lines.append("")
        lines.append(f"{'block':<{name_w}}" + "".join(f"{h:>{w}}"[-w:] for h, _, w in panel))
        for i, n in enumerate(names):
            lines.append(f"{n:<{name_w}}" + "".join(f"{c[i]:>{w}}" for _, c, w in panel))
    if any(combined):
        lines += ["", "~ combined: the value absorbs parameters held at 0 (what it estimates:",
                  "  its estimand in the block's report.json)"]
    bad = table[table["status"].isin(["failed", "error"])]
    if len(bad):
        lines += ["", f"{len(bad)} block{'s' * (len(bad) != 1)} failed:"]
        for _, r in bad.iterrows():
            lines += textwrap.wrap(f"{r['block']}: {r['message']}", width, initial_indent="  ",
                                   subsequent_indent="    ", break_long_words=True)
    return "\n".join(lines)


def counts(table: pd.DataFrame) -> dict[str, int]:
    """Blocks by status: ok, skipped, failed (input or computation, worker died), error
    (internal)."""
    return {s: int((table["status"] == s).sum()) for s in ("ok", "skipped", "failed", "error")}
