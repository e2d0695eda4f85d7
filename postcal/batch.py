"""Many blocks in one run (``postcal batch``): locally in processes or on a Dask cluster.

A block is a file (``name.csv``) or a folder holding ``block.csv`` and optionally
``postcal.yaml`` (overlaid on the common configuration) and ``control.csv``.  Every block is
solved by :func:`run_one` in a worker; a failing block becomes a row with its message and never
stops the others.  The outputs of a block do not depend on where or in which order it ran.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import InputError, PostcalError

OUTPUTS = ("corrected.csv", "report.json")


@dataclass(frozen=True)
class Job:
    """One block of a batch."""

    name: str  # output folder name (unique within the batch)
    block: str  # block file
    config: str | None  # the block's own postcal.yaml
    control: str | None  # the block's control.csv

    def inputs(self, common_config: str | None) -> list[str]:
        return [p for p in (self.block, self.config, self.control, common_config) if p]


def discover(paths: Iterable[str]) -> list[Job]:
    """Jobs for files and folders; names made unique with a numeric suffix where they clash."""
    jobs, seen = [], {}
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            block = p / "block.csv"
            if not block.is_file():
                raise InputError(f"{p}: a block folder needs a block.csv")
            cfg, ctrl = p / "postcal.yaml", p / "control.csv"
            name = p.resolve().name
            job = (str(block), str(cfg) if cfg.is_file() else None,
                   str(ctrl) if ctrl.is_file() else None)
        elif p.is_file():
            name, job = p.stem, (str(p), None, None)
        else:
            raise InputError(f"{p}: no such block file or folder")
        n = seen.get(name, 0)
        seen[name] = n + 1
        jobs.append(Job(name if n == 0 else f"{name}-{n + 1}", *job))
    if not jobs:
        raise InputError("no blocks given")
    return jobs


def up_to_date(job: Job, out_dir: str, common_config: str | None) -> bool:
    """True if every output of the block exists and is newer than every input."""
    folder = Path(out_dir) / job.name
    outs = [folder / o for o in OUTPUTS]
    if not all(o.is_file() for o in outs):
        return False
    newest_in = max(os.path.getmtime(p) for p in job.inputs(common_config))
    return min(o.stat().st_mtime for o in outs) > newest_in


def run_one(job: Job, out_dir: str, common_config: str | None, method: str = "direct",
            overrides: dict | None = None, plots: bool = False) -> dict:
    """Solve one block and write its outputs; returns its summary row (never raises for a
    problem of the block itself)."""
    from .correction import corrected_table
    from .pipeline import solve
    from .reading import read_block, read_config, read_control, write_csv, write_json

    t0 = time.perf_counter()
    row = {"block": job.name, "status": "ok", "message": ""}
    try:
        cfg = read_config(common_config)
        if job.config:
            cfg = read_config(job.config, base=cfg)
        if overrides:
            cfg = cfg.with_overrides(**overrides)
        block = read_block(job.block)
        control = read_control(job.control, block) if job.control and method == "rigorous" else None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # kept in the report
            result = solve(block, cfg, method=method, control=control)
        folder = Path(out_dir) / job.name
        folder.mkdir(parents=True, exist_ok=True)
        write_csv(folder / "corrected.csv", corrected_table(block, result.corrections))
        write_json(folder / "report.json", result.to_dict())
        if plots:  # what postcal solve --plots writes
            from .figures import write_report

            write_report(result.to_dict(), folder / "figures")
        row.update(summary_of(result.to_dict()))
    except PostcalError as exc:
        row.update(status="failed", message=str(exc))
    except Exception as exc:  # a bug must not stop the batch either; say what it was
        row.update(status="failed", message=f"internal error: {type(exc).__name__}: {exc}")
    row["seconds"] = round(time.perf_counter() - t0, 3)
    return row


def summary_of(report: dict) -> dict:
    """The summary columns of one block from its report."""
    blk = report["block"]
    out = {"models": report["counts"]["models"], "tie_pairs": blk["tie_pairs"],
           "sigma0": blk["sigma0"]}
    for k in "xyz":
        out[f"rms_before_{k}"] = report["discrepancies"]["rms_before"][k]
        out[f"rms_after_{k}"] = report["discrepancies"]["rms_after"][k]
    for name, p in blk["parameters"].items():
        if p["status"] == "estimated" and "derived" not in p.get("note", ""):
            out[name] = p["value"]
            out[f"{name}_sd"] = p["sigma"]
    return out


def resumed(job: Job, out_dir: str) -> dict:
    import json

    report = json.loads((Path(out_dir) / job.name / "report.json").read_text(encoding="utf-8"))
    return {"block": job.name, "status": "ok", "message": "up to date (--resume)",
            **summary_of(report), "seconds": 0.0}


def run_batch(jobs: list[Job], out_dir: str, common_config: str | None, method: str = "direct",
              n_jobs: int = 1, scheduler: str | None = None, resume: bool = False,
              progress: Callable[[int], None] | None = None, overrides: dict | None = None,
              plots: bool = False) -> pd.DataFrame:
    """Run every job; rows in the order of ``jobs`` whatever the order of completion."""
    rows: dict[int, dict] = {}
    todo = []
    for i, job in enumerate(jobs):
        if resume and up_to_date(job, out_dir, common_config):
            rows[i] = resumed(job, out_dir)
            if progress:
                progress(1)
        else:
            todo.append(i)
    args = [(jobs[i], out_dir, common_config, method, overrides, plots) for i in todo]
    for i, row in zip(todo, _execute(args, n_jobs, scheduler, progress)):
        rows[i] = row
    return summary_table([rows[i] for i in range(len(jobs))])


def _execute(args: list[tuple], n_jobs: int, scheduler: str | None,
             progress: Callable[[int], None] | None) -> list[dict]:
    out: list[dict | None] = [None] * len(args)
    if scheduler:
        return _execute_dask(args, scheduler, progress)
    if n_jobs <= 1 or len(args) <= 1:
        for k, a in enumerate(args):
            out[k] = run_one(*a)
            if progress:
                progress(1)
        return out
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(max_workers=n_jobs) as pool:
        futures = {pool.submit(run_one, *a): k for k, a in enumerate(args)}
        for fut in as_completed(futures):
            out[futures[fut]] = fut.result()
            if progress:
                progress(1)
    return out


def _execute_dask(args: list[tuple], scheduler: str, progress) -> list[dict]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise InputError("--scheduler needs Dask: pip install 'postcal[dask]'") from None
    out: list[dict | None] = [None] * len(args)
    try:
        client = Client(scheduler, timeout="3s")
    except (OSError, TimeoutError) as exc:
        raise InputError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    try:
        futures = [client.submit(run_one, *a, pure=False) for a in args]
        index = {f.key: k for k, f in enumerate(futures)}
        for fut in as_completed(futures):
            out[index[fut.key]] = fut.result()
            if progress:
                progress(1)
    finally:
        client.close()
    return out


FIRST = ["block", "status", "models", "tie_pairs", "sigma0", "rms_before_x", "rms_before_y",
         "rms_before_z", "rms_after_x", "rms_after_y", "rms_after_z"]


def summary_table(rows: list[dict]) -> pd.DataFrame:
    """One row per block: fixed columns first, then parameters (value, sd), message, seconds."""
    table = pd.DataFrame(rows)
    params = [c for c in table.columns if c not in FIRST + ["message", "seconds"]]
    order = [c for c in FIRST if c in table] + params + ["message", "seconds"]
    return table.reindex(columns=order)


def format_summary(table: pd.DataFrame, angle_unit_scale: float = 1.0, angle_unit: str = "rad") -> str:
    """The printed table: block, status, models, pairs, sigma0, RMS z before/after, the RO
    parameters with their sd in the display unit, seconds (every parameter and RMS component
    is in summary.csv); failures with their message below."""
    ro = [c for c in ("phi1", "kappa1", "phi2", "omega2", "kappa2") if c in table]
    head = (f"{'block':<20}{'status':<8}{'models':>7}{'pairs':>7}{'sigma0':>8}"
            f"{'RMS z before':>13}{'after (mm)':>11}"
            + "".join(f"{c + ' ' + angle_unit + ' (sd)':>20}" for c in ro) + f"{'s':>7}")
    lines = [head]
    def num(v, width: int, digits: int) -> str:
        ok = isinstance(v, (int, float, np.floating)) and np.isfinite(v)
        return f"{v:>{width}.{digits}f}" if ok else f"{'-':>{width}}"

    for _, r in table.iterrows():
        cells = "".join(num(r[c] * angle_unit_scale, 11, 3)
                        + (f"({r[c + '_sd'] * angle_unit_scale:.3f})".rjust(9)
                           if np.isfinite(r.get(c + "_sd", np.nan)) else f"{'':>9}")
                        for c in ro)
        lines.append(f"{str(r['block'])[:19]:<20}{r['status']:<8}{num(r.get('models'), 7, 0)}"
                     f"{num(r.get('tie_pairs'), 7, 0)}{num(r.get('sigma0'), 8, 3)}"
                     f"{num(1000 * r.get('rms_before_z', np.nan), 13, 1)}"
                     f"{num(1000 * r.get('rms_after_z', np.nan), 11, 1)}"
                     f"{cells}{num(r['seconds'], 7, 2)}")
    failed = table[table["status"] == "failed"]
    if len(failed):
        lines += ["", f"{len(failed)} block(s) failed:"]
        lines += [f"  {r['block']}: {r['message']}" for _, r in failed.iterrows()]
    return "\n".join(lines)
