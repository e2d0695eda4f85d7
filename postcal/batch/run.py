"""Many blocks in one run (``postcal batch``): :func:`run_batch` runs every block of the batch
(:mod:`.jobs`) in the workers (:mod:`.workers`) and gathers the summary (:mod:`.summary`).

Every block is solved by :func:`run_one` in a worker process (the solve action,
:mod:`postcal.actions.solve`); a failing block becomes a row with its message and never stops
the others.

Each block's outputs are written through one output plan (:mod:`postcal.io.outputs`: temporary
files and a staging folder for the figures, moved into place together when the block is done)
and last of all ``job.json``: the job key (a hash of the block's input files, the
common configuration, the method and the options) and a hash of every output.  ``--resume``
skips a block only if its ``job.json`` holds the same key and its outputs are intact, so a run
killed at any moment is completed by ``--resume`` without redoing finished blocks.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..actions import solve as solve_action
from ..actions.solve import read_settings, write_outputs
from ..errors import InputError, PostcalError
from ..io.atomic import CreatedMeanwhile, atomic_write, pid_alive
from ..io.outputs import OutputPlan
from .jobs import FIGURES, JOB_FILE, JOB_FORMAT, OUTPUTS, Job, job_key, sha256_file
from .summary import summary_of, summary_table
from .workers import execute_dask, execute_local, failed_row

Progress = Callable[[int, int], None]  # (blocks finished, blocks in all); also called to tick


def _output_hashes(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): sha256_file(p)
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != JOB_FILE
            and not any(part.startswith(".") for part in p.relative_to(folder).parts)}


def run_one(job: Job, out_dir: str, common_config: str | None, method: str = "rigorous",
            overrides: dict[str, Any] | None = None, plots: bool = False, key: str | None = None,
            words: Mapping[str, str] | None = None, replace: bool = True) -> dict[str, Any]:
    """Solve one block and write its outputs, ``job.json`` last.

    Parameters
    ----------
    job : Job
        The block.
    out_dir : str
        The batch's output folder; the block's outputs go to ``out_dir/job.folder``.
    common_config : str, optional
        The common configuration.
    method : str
        ``"direct"`` or ``"rigorous"`` (with the folder's control.csv).
    overrides : dict, optional
        Configuration sections overriding the files.
    plots : bool
        Also the figures (``figures/``, as ``postcal solve --plots``).
    key : str, optional
        The job key stored in ``job.json`` (default: computed here).
    words : mapping, optional
        How the report and the messages name settings (:func:`postcal.errors.reword`; the
        command line gives its flags).
    replace : bool
        Whether the block's earlier outputs may be replaced (``--force``, or ``--resume`` of a
        block with outputs at the start of the batch).  False: the block folder had no
        outputs when the batch started, and outputs that another run wrote there since are
        never replaced nor removed (the atomic no-replace step of the output plan); the block
        fails with a message that says so (:data:`CONFLICT`).

    Returns
    -------
    dict
        The block's summary row (raw units: rad, um, m).  It never raises for a problem of the
        block: status ``"failed"`` for an input or computation error, ``"error"`` for an internal
        error (message ``internal error: <type>: <message>``).
    """
    t0 = time.perf_counter()
    row: dict[str, Any] = {"block": job.name, "status": "ok", "message": ""}
    folder = Path(out_dir) / job.folder
    owned = replace  # whether what the folder holds is this block's to remove after a failure
    try:
        if job.problem:
            raise InputError(job.problem)
        if folder.resolve().parent != Path(out_dir).resolve():  # folder_name: never
            raise InputError(f"{job.block}: block name {job.name!r} gives no output folder inside "
                             "--out; rename the block")
        if key is None:
            key = job_key(job, common_config, method, overrides, plots)
        if replace:
            (folder / JOB_FILE).unlink(missing_ok=True)  # from here on: not up to date
        else:
            _check_unclaimed(folder)  # another run's outputs: not ours to remove
        _remove_leftovers(folder)
        cfg = read_settings([common_config, job.config], overrides)
        done = solve_action.run(job.block, cfg, method=method,
                                control=job.control if job.control and method == "rigorous" else None,
                                words=words)
        report = done.report(figures=False)  # what the summary table reads
        folder.mkdir(parents=True, exist_ok=True)
        # with replace, the batch replaces a block's outputs (checked before); without, a file
        # that appeared since the start is never replaced: the plan's no-replace step
        _write_block(done, folder, plots, replace)
        owned = True  # written: this block's outputs
        if not plots and replace:
            shutil.rmtree(folder / FIGURES, ignore_errors=True)  # of an earlier run with --plots
        record = {"postcal_job": JOB_FORMAT, "key": key, "block": job.name, "method": method,
                  "outputs": _output_hashes(folder)}
        data = (json.dumps(record, indent=2) + "\n").encode("utf-8")
        with OutputPlan(force=replace):
            atomic_write(folder / JOB_FILE, lambda handle: handle.write(data))
        row.update(summary_of(report))
        if job.folder != job.name:
            row["message"] = f"outputs in {job.folder}/"
    except (PostcalError, OSError) as exc:
        row.update(status="failed", message=exc.worded(words) if words and
                   isinstance(exc, PostcalError) else str(exc))
        if isinstance(exc, CreatedMeanwhile):  # another run's files: left as they are
            row["conflict"] = True
        elif owned:
            _remove_outputs(folder)
    except Exception as exc:  # a bug must not stop the batch either; say what it was
        row.update(status="error", message=f"internal error: {type(exc).__name__}: {exc}")
        if owned:
            _remove_outputs(folder)
    row["seconds"] = time.perf_counter() - t0
    return row


CONFLICT = ("another run wrote outputs there after this batch started (two batches on one "
            "--out?); they were not replaced and this block wrote none of its outputs; use "
            "--force to replace them, or another --out")


class Conflict(CreatedMeanwhile):
    """A block's folder received another run's outputs after the batch started."""


def _check_unclaimed(folder: Path) -> None:
    """Refuse a block folder that holds outputs of another run (it had none at the start)."""
    if folder.is_dir() and any((folder / n).exists() for n in (JOB_FILE, *OUTPUTS, FIGURES)):
        raise Conflict(f"{folder}: {CONFLICT}")


def _write_block(done: Any, folder: Path, plots: bool, replace: bool) -> None:
    """The outputs of a block, all together or none (one output plan); ``replace``: over the
    block's earlier outputs, else never over a file that appeared meanwhile."""
    plan = OutputPlan(force=replace)

    def figures_staged(target: str | os.PathLike[str], write: Callable[[Path], Any]) -> None:
        with plan.staged_dir(target, whole=replace) as stage:  # the old figures go
            write(stage)

    try:
        with plan:  # every output of the block appears together, or none
            write_outputs(done, corrected=folder / "corrected.csv",
                          report=folder / "report.json",
                          figures=folder / FIGURES if plots else None,  # as postcal solve --plots
                          put_folder=figures_staged)
    except CreatedMeanwhile:
        raise Conflict(f"{folder}: {CONFLICT}") from None


def _remove_leftovers(folder: Path) -> None:
    """Temporary files and staging folders (``.NAME.PID-XXXX.tmp``) of a run that was killed
    while writing this block, and those of older versions (``.tmp-*``, ``.old-*``)."""
    if not folder.is_dir():
        return
    for p in [*folder.glob(".*.tmp"), *folder.glob(".tmp-*"), *folder.glob(".old-*")]:
        pid = p.name[:-len(".tmp")].rsplit(".", 1)[-1].split("-", 1)[0] \
            if p.name.endswith(".tmp") else ""
        if pid.isdigit() and int(pid) != os.getpid() and pid_alive(int(pid)):
            continue  # a running process's (another batch on the same --out)
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def _remove_outputs(folder: Path) -> None:
    """After a failure: no outputs that do not belong to the current inputs (the figures and
    report.html of an earlier run with --plots included)."""
    for name in (JOB_FILE, *OUTPUTS):
        with contextlib.suppress(OSError):
            (folder / name).unlink(missing_ok=True)
    shutil.rmtree(folder / FIGURES, ignore_errors=True)


RUNNER: Callable[..., dict[str, Any]] = run_one  # what the workers call (replaceable for fault tests)


def up_to_date(job: Job, out_dir: str | os.PathLike[str], key: str) -> dict[str, Any] | None:
    """The summary row of a block whose outputs belong to ``key`` and are intact, else None.

    Parameters
    ----------
    job : Job
        The block.
    out_dir : path-like
        The batch's output folder.
    key : str
        The block's current job key (:func:`job_key`).

    Returns
    -------
    dict or None
        Status ``"skipped"``, message ``"up to date"``, the values of its report.
    """
    folder = Path(out_dir) / job.folder
    try:
        record = json.loads((folder / JOB_FILE).read_text(encoding="utf-8"))
        if record.get("postcal_job") != JOB_FORMAT or record.get("key") != key:
            return None
        outputs = record["outputs"]
        if not set(OUTPUTS) <= set(outputs):
            return None
        for rel, digest in outputs.items():
            if sha256_file(folder / rel) != digest:
                return None
        report = json.loads((folder / "report.json").read_text(encoding="utf-8"))
        values = summary_of(report)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return {"block": job.name, "status": "skipped", "message": "up to date", **values,
            "seconds": np.nan}


def run_batch(jobs: list[Job], out_dir: str, common_config: str | None, method: str = "rigorous",
              n_jobs: int = 1, scheduler: str | None = None, resume: bool = False,
              progress: Progress | None = None, overrides: dict[str, Any] | None = None,
              plots: bool = False, angle_unit: str = "mgon",
              runner: Callable[..., dict[str, Any]] | None = None,
              words: Mapping[str, str] | None = None, force: bool = False) -> pd.DataFrame:
    """Run every job; rows in the order of ``jobs`` whatever the order of completion.

    Parameters
    ----------
    jobs : list of Job
        From :func:`discover`.
    out_dir : str
        The output folder (created).
    common_config : str, optional
        The common configuration.
    method : str
        ``"direct"`` or ``"rigorous"``.
    n_jobs : int
        Worker processes on this machine (each block runs in a worker, also for 1).
    scheduler : str, optional
        Address of a Dask distributed scheduler instead of local workers.
    resume : bool
        Skip the blocks that are up to date (:func:`up_to_date`).
    progress : callable, optional
        ``progress(finished, total)``, called at each finished block and a few times a second.
    overrides : dict, optional
        Configuration sections overriding the files.
    plots : bool
        Also each block's figures.
    angle_unit : str
        Unit of the angles in the summary (a key of :data:`postcal.config.ANGLE_UNITS`).
    runner : callable, optional
        What a worker calls for a block, with :func:`run_one`'s arguments (default
        :data:`RUNNER`).
    words : mapping, optional
        How the reports and the messages name settings (:func:`run_one`).
    force : bool
        Replace any block's outputs; else only those of a block whose folder held outputs at
        the start (``--resume``): the plan of the start holds to the end (:func:`run_one`,
        ``replace``).

    Returns
    -------
    pandas.DataFrame
        The summary (:func:`summary_table`); ``attrs["conflicts"]``: the blocks refused because
        another run wrote into their folders meanwhile.
    """
    runner = runner or RUNNER
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    rows: dict[int, dict[str, Any]] = {}
    todo: list[tuple[int, tuple[Any, ...]]] = []
    for i, job in enumerate(jobs):
        if job.problem:
            rows[i] = failed_row(job, job.problem)
            continue
        try:
            key = job_key(job, common_config, method, overrides, plots)
        except OSError as exc:
            rows[i] = failed_row(job, f"cannot read an input: {exc}")
            continue
        if resume and (row := up_to_date(job, out_dir, key)) is not None:
            rows[i] = row
            continue
        replace = force or _has_outputs(Path(out_dir) / job.folder)  # as at the start
        todo.append((i, (job, str(out_dir), common_config, method, overrides, plots, key,
                         dict(words) if words else None, replace)))
    total = len(jobs)

    def done(n: int) -> None:
        if progress:
            progress(len(rows) + n, total)

    done(0)
    if scheduler:
        rows.update(execute_dask(todo, scheduler, runner, done))
    else:
        rows.update(execute_local(todo, n_jobs, runner, done))
    table = summary_table([rows[i] for i in range(total)], angle_unit)
    table.attrs["conflicts"] = [jobs[i].name for i in range(total) if rows[i].get("conflict")]
    return table


def _has_outputs(folder: Path) -> bool:
    """A block folder that holds anything (what :func:`check_outputs` refuses without
    ``--force`` or ``--resume``)."""
    try:
        return folder.is_dir() and any(folder.iterdir())
    except OSError:
        return False
