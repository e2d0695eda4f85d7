"""Many blocks in one run (``postcal batch``): locally in worker processes or on a Dask cluster.

A block is a file (``name.csv``) or a folder holding ``block.csv`` and optionally
``postcal.yaml`` (overlaid on the common configuration) and ``control.csv``.  Its name (the
folder name or the file's stem) names its output folder ``<out>/<name>/``; a name that could
leave ``--out`` or hide there (``..`` from ``...csv``, ``.`` from ``..csv``, any name starting
with a dot, control characters) names it by a slug and a hash instead (:func:`folder_name`);
two blocks of one batch with the same output folder are a usage error, so that a name never
depends on the order of the arguments.

Every block is solved by :func:`run_one` in a worker process; a failing block becomes a row with
its message and never stops the others, and so does a worker that dies (``worker died``): the
dead worker is replaced and the batch goes on.  Workers die with the parent (``PR_SET_PDEATHSIG``
on Linux, and a watchdog thread polling the parent elsewhere) and use one BLAS thread, so that
the outputs of a block do not depend on where, with how many workers or in which order it ran.

Each block's outputs are written through one output plan (:mod:`postcal.io.outputs`: temporary
files and a staging folder for the figures, moved into place together when the block is done)
and last of all ``job.json``: the job key (a hash of the block's input files, the
common configuration, the method and the options) and a hash of every output.  ``--resume``
skips a block only if its ``job.json`` holds the same key and its outputs are intact, so a run
killed at any moment is completed by ``--resume`` without redoing finished blocks.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import shutil
import signal
import sys
import textwrap
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .. import __version__
from ..actions.solve import read_settings, solve_file, write_outputs
from ..config import ANGLE_UNITS
from ..core.parameters import RO_NAMES, unit_of
from ..core.records import parameters_from_dict
from ..errors import InputError, PostcalError
from ..io.atomic import atomic_write, pid_alive
from ..io.outputs import OutputPlan

OUTPUTS = ("corrected.csv", "report.json")
FIGURES = "figures"  # the folder of --plots in a block's output folder
JOB_FILE = "job.json"
SUMMARY = "summary.csv"
# version of job.json, the job key and the outputs; bump when one changes (2: the outputs of
# postcal solve: rows of rejected tie pairs flagged, report.json with uncorrected_rows)
JOB_FORMAT = 2
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}
WIDTH = 100  # of the printed summary

Progress = Callable[[int, int], None]  # (blocks finished, blocks in all); also called to tick


@dataclass(frozen=True)
class Job:
    """One block of a batch.

    Attributes
    ----------
    name : str
        Output folder name (unique within the batch).
    block : str
        The block file (absolute path).
    config : str or None
        The block's own postcal.yaml.
    control : str or None
        The block's control.csv.
    problem : str or None
        Why the block cannot be run (missing path, folder without block.csv); the block's
        failure row carries it.
    """

    name: str
    block: str
    config: str | None = None
    control: str | None = None
    problem: str | None = None

    def inputs(self, common_config: str | None = None) -> list[str]:
        """The input files of the block (and the common configuration, if given)."""
        return [p for p in (self.block, self.config, self.control, common_config) if p]

    @property
    def folder(self) -> str:
        """The name of the block's output folder in ``--out`` (:func:`folder_name`)."""
        return folder_name(self.name)


_PLAIN = re.compile(r"[^./\x00-\x1f\x7f][^/\x00-\x1f\x7f]*")


def folder_name(name: str) -> str:
    """The output folder of a block called ``name``: a name that stays inside ``--out``.

    The name itself when it is a plain folder name: not empty, not starting with a dot (``.``,
    ``..``, hidden names, postcal's temporaries), no slash or control character, at most 100
    bytes.  Otherwise a slug (letters, digits, ``.``, ``_``, ``-``; leading dots dropped; at
    most 60 characters; ``block`` if nothing is left) and the first 8 hexadecimal digits of
    the name's SHA-256: ``...csv`` (stem ``..``) is written to ``block-<hash>/``, never to the
    parent of ``--out``.

    Parameters
    ----------
    name : str
        The block's name (its folder's name or its file's stem).

    Returns
    -------
    str
        One path component, never ``.`` or ``..``.
    """
    if _PLAIN.fullmatch(name) and len(name.encode("utf-8", "surrogateescape")) <= 100:
        return name
    slug = re.sub(r"[^A-Za-z0-9._-]", "_", name).lstrip(".")[:60] or "block"
    digest = hashlib.sha256(name.encode("utf-8", "surrogateescape")).hexdigest()[:8]
    return f"{slug}-{digest}"


def discover(paths: Iterable[str | os.PathLike[str]]) -> list[Job]:
    """Jobs for block files and folders, in the order given.

    Parameters
    ----------
    paths : iterable of path-like
        Block files and block folders.

    Returns
    -------
    list of Job
        One job per path; a missing path or a folder without block.csv is a job with a
        ``problem`` (the block's failure row), not an exception.

    Raises
    ------
    InputError
        No paths, or two paths giving blocks of the same name (naming both paths).
    """
    jobs: list[Job] = []
    where: dict[str, str] = {}  # output folder -> the path given
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            name = p.resolve().name
            block, cfg, ctrl = p / "block.csv", p / "postcal.yaml", p / "control.csv"
            if block.is_file():
                job = Job(name, str(block.resolve()), str(cfg.resolve()) if cfg.is_file() else None,
                          str(ctrl.resolve()) if ctrl.is_file() else None)
            else:
                job = Job(name, str(block.absolute()), problem=f"{p}: a block folder needs a block.csv")
        elif p.is_file():
            job = Job(p.stem, str(p.resolve()))
        else:
            job = Job(p.stem or p.name, str(p.absolute()), problem=f"{p}: no such block file or folder")
        if job.folder in where:
            same = "the same block given twice" if where[job.folder] == str(p) else "the same name"
            raise InputError(f"{where[job.folder]} and {p}: {same} ({job.folder!r}); the output "
                             "folder of a block is its folder or file name, so block names must be "
                             "unique")
        where[job.folder] = str(p)
        jobs.append(job)
    if not jobs:
        raise InputError("no blocks given")
    return jobs


def check_outputs(jobs: list[Job], out_dir: str | os.PathLike[str], common_config: str | None = None,
                  force: bool = False, resume: bool = False) -> None:
    """Refuse (before any work) outputs that would replace an input or, without ``force`` or
    ``resume``, an earlier output.

    Parameters
    ----------
    jobs : list of Job
        The blocks of the batch.
    out_dir : path-like
        The output folder: ``summary.csv`` and one folder per block.
    common_config : str, optional
        The common configuration (an input too).
    force : bool
        Replace existing outputs.
    resume : bool
        Keep up-to-date blocks and replace the others (not an overwrite).

    Raises
    ------
    InputError
        Naming the file: an output is an input, an output folder holds an input, ``out_dir`` is
        the folder of an input block file, or (without ``force``/``resume``) outputs exist.
    """
    out = Path(out_dir)
    root = out.resolve()
    inputs = {Path(p).resolve(): job.name for job in jobs for p in job.inputs() if Path(p).exists()}
    if common_config and Path(common_config).exists():
        inputs.setdefault(Path(common_config).resolve(), "common configuration")
    summary = root / SUMMARY
    if summary in inputs:
        raise InputError(f"{out / SUMMARY}: this is an input; postcal never overwrites its input "
                         f"(choose another --out)")
    for job in jobs:
        folder = root / job.folder
        if folder.parent != root:  # folder_name gives one plain component: never happens
            raise InputError(f"{job.block}: block name {job.name!r} gives no output folder "
                             "inside --out; rename the block")
        if folder == summary:  # a block folder named summary.csv: its outputs would be the summary
            raise InputError(f"{out / job.folder}: the output folder of block {job.name!r} would "
                             f"be the batch summary {SUMMARY}; rename the block's folder")
        for src in inputs:
            if src == folder or folder in src.parents:
                raise InputError(f"{out / job.folder}: the output folder of block {job.name!r} "
                                 f"holds the input {src}; choose another --out")
        for given in job.inputs():
            if Path(given).exists() and Path(given).parent.resolve() == root:
                raise InputError(f"{out}: this is the folder of the input {given}; choose another "
                                 f"--out (outputs there would be taken for blocks next time)")
    if force or resume:
        return
    existing = [out / SUMMARY] if summary.exists() else []
    existing += [out / j.folder for j in jobs
                 if (root / j.folder).is_dir() and any((root / j.folder).iterdir())]
    if existing:
        more = f" (and {len(existing) - 1} more)" if len(existing) > 1 else ""
        raise InputError(f"{existing[0]}: exists already{more}; use --force to replace the outputs, "
                         f"or --resume to rerun only the blocks whose inputs changed")


def _sha256_file(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def job_key(job: Job, common_config: str | None, method: str = "rigorous",
            overrides: dict[str, Any] | None = None, plots: bool = False) -> str:
    """The job key: a hash of everything the outputs of a block depend on.

    The content (not the names or times) of block.csv, the block's postcal.yaml and
    control.csv and of the common configuration, the method, the configuration overrides, whether
    figures are drawn, the postcal version and the job format.

    Parameters
    ----------
    job : Job
        The block.
    common_config : str, optional
        The common configuration file.
    method : str
        ``"direct"`` or ``"rigorous"``.
    overrides : dict, optional
        Configuration sections overriding the files.
    plots : bool
        Figures are drawn.

    Returns
    -------
    str
        Hexadecimal SHA-256.

    Raises
    ------
    OSError
        An input cannot be read.
    """
    def content(path: str | None) -> str | None:
        return _sha256_file(path) if path else None

    parts = {"job_format": JOB_FORMAT, "postcal": __version__, "method": method,
             "overrides": overrides or {}, "plots": bool(plots),
             "block.csv": content(job.block), "postcal.yaml": content(job.config),
             "control.csv": content(job.control), "common_config": content(common_config)}
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _output_hashes(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): _sha256_file(p)
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != JOB_FILE
            and not any(part.startswith(".") for part in p.relative_to(folder).parts)}


def run_one(job: Job, out_dir: str, common_config: str | None, method: str = "rigorous",
            overrides: dict[str, Any] | None = None, plots: bool = False, key: str | None = None) -> dict[str, Any]:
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
    try:
        if job.problem:
            raise InputError(job.problem)
        if folder.resolve().parent != Path(out_dir).resolve():  # folder_name: never
            raise InputError(f"{job.block}: block name {job.name!r} gives no output folder inside "
                             "--out; rename the block")
        if key is None:
            key = job_key(job, common_config, method, overrides, plots)
        (folder / JOB_FILE).unlink(missing_ok=True)  # from here on the block is not up to date
        _remove_leftovers(folder)
        cfg = read_settings([common_config, job.config], overrides)
        solved = solve_file(job.block, cfg, method=method,
                            control=job.control if job.control and method == "rigorous" else None)
        report = solved.report()
        folder.mkdir(parents=True, exist_ok=True)
        plan = OutputPlan(force=True)  # the batch replaces a block's outputs (checked before)

        def figures_staged(target: str | os.PathLike[str], write: Callable[[Path], Any]) -> None:
            with plan.staged_dir(target, whole=True) as stage:  # the old figures go
                write(stage)

        with plan:  # every output of the block appears together, or none
            write_outputs(solved, corrected=folder / "corrected.csv",
                          report=folder / "report.json",
                          figures=folder / FIGURES if plots else None,  # as postcal solve --plots
                          put_folder=figures_staged)
        if not plots:
            shutil.rmtree(folder / FIGURES, ignore_errors=True)  # of an earlier run with --plots
        record = {"postcal_job": JOB_FORMAT, "key": key, "block": job.name, "method": method,
                  "outputs": _output_hashes(folder)}
        data = (json.dumps(record, indent=2) + "\n").encode("utf-8")
        atomic_write(folder / JOB_FILE, lambda handle: handle.write(data))
        row.update(summary_of(report))
        if job.folder != job.name:
            row["message"] = f"outputs in {job.folder}/"
    except (PostcalError, OSError) as exc:
        row.update(status="failed", message=str(exc))
        _remove_outputs(folder)
    except Exception as exc:  # a bug must not stop the batch either; say what it was
        row.update(status="error", message=f"internal error: {type(exc).__name__}: {exc}")
        _remove_outputs(folder)
    row["seconds"] = time.perf_counter() - t0
    return row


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
    for p in parameters_from_dict(blk["parameters"]):
        if p.status.is_unknown:
            out[p.name] = p.value
            out[f"{p.name}_sd"] = p.sigma
    return out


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
            if _sha256_file(folder / rel) != digest:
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
              runner: Callable[..., dict[str, Any]] | None = None) -> pd.DataFrame:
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

    Returns
    -------
    pandas.DataFrame
        The summary (:func:`summary_table`).
    """
    runner = runner or RUNNER
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    rows: dict[int, dict[str, Any]] = {}
    todo: list[tuple[int, tuple[Any, ...]]] = []
    for i, job in enumerate(jobs):
        if job.problem:
            rows[i] = _failed_row(job, job.problem)
            continue
        try:
            key = job_key(job, common_config, method, overrides, plots)
        except OSError as exc:
            rows[i] = _failed_row(job, f"cannot read an input: {exc}")
            continue
        if resume and (row := up_to_date(job, out_dir, key)) is not None:
            rows[i] = row
            continue
        todo.append((i, (job, str(out_dir), common_config, method, overrides, plots, key)))
    total = len(jobs)

    def done(n: int) -> None:
        if progress:
            progress(len(rows) + n, total)

    done(0)
    if scheduler:
        rows.update(_execute_dask(todo, scheduler, runner, done))
    else:
        rows.update(_execute_local(todo, n_jobs, runner, done))
    return summary_table([rows[i] for i in range(total)], angle_unit)


def _failed_row(job: Job, message: str, status: str = "failed") -> dict[str, Any]:
    return {"block": job.name, "status": status, "message": message, "seconds": np.nan}


# -- local workers ---------------------------------------------------------------------------

@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """Temporarily set environment variables (inherited by processes started meanwhile)."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def _without_main() -> Iterator[None]:
    """Start processes that do not import the parent's ``__main__``: the worker code lives in
    postcal, and a script without ``if __name__ == "__main__"`` must not run again in each
    worker (as it would with the spawn and forkserver start methods)."""
    from multiprocessing import spawn

    real = spawn.get_preparation_data

    def preparation(name: str) -> dict[str, Any]:
        data = real(name)
        data.pop("init_main_from_path", None)
        data.pop("init_main_from_name", None)
        return data

    spawn.get_preparation_data = preparation
    try:
        yield
    finally:
        spawn.get_preparation_data = real


def _context() -> Any:
    """The multiprocessing context of the workers: a fork server started with one BLAS thread
    and postcal loaded (cheap workers, clean state); spawn where there is no fork server."""
    import multiprocessing as mp

    if "forkserver" in mp.get_all_start_methods():
        from multiprocessing import forkserver

        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["postcal.batch.batch", "postcal.fit.solve", "postcal.io.block"])
        with _without_main(), _environment(WORKER_ENV):
            forkserver.ensure_running()  # a no-op if it runs already
        return ctx
    return mp.get_context("spawn")


def _die_with_parent(parent_pid: int) -> None:
    """Make this worker end when the batch's process ends, however it ends."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG of the direct parent
    first_ppid = os.getppid()

    def watch() -> None:  # also when the parent died before prctl, or on other systems
        while True:
            if os.getppid() != first_ppid or not pid_alive(parent_pid):
                os._exit(1)
            time.sleep(0.5)

    if not pid_alive(parent_pid):
        os._exit(1)
    threading.Thread(target=watch, name="postcal-parent-watch", daemon=True).start()


def _worker_main(conn: Any, parent_pid: int) -> None:
    """A worker: receive (index, runner, args), send (index, row), until None or EOF."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    _die_with_parent(parent_pid)
    os.environ.update(WORKER_ENV)  # for libraries loaded from here on
    with contextlib.suppress(ImportError):  # BLAS loaded before (a fork server started elsewhere)
        from threadpoolctl import threadpool_limits  # type: ignore[import-not-found, unused-ignore]  # optional, untyped

        threadpool_limits(1)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        index, runner, args = task
        try:
            row = runner(*args)
        except Exception as exc:  # the runner itself failed: an internal error of this block
            row = _failed_row(args[0], f"internal error: {type(exc).__name__}: {exc}", "error")
        try:
            conn.send((index, row))
        except OSError:  # the parent is gone
            return
        except Exception as exc:  # e.g. a row that does not pickle
            with contextlib.suppress(OSError):
                conn.send((index, _failed_row(args[0], f"internal error: {type(exc).__name__}: "
                                              f"{exc}", "error")))


class _Worker:
    def __init__(self, ctx: Any) -> None:
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, args=(child, os.getpid()), daemon=True,
                                name="postcal-batch-worker")
        with _without_main(), _environment(WORKER_ENV):
            self.proc.start()
        child.close()
        self.task: tuple[int, Job] | None = None

    def stop(self) -> None:
        with contextlib.suppress(Exception):
            self.conn.send(None)
        self.proc.join(timeout=2)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=2)
        self.conn.close()


def _died(job: Job, exitcode: int | None) -> dict[str, Any]:
    if exitcode is not None and exitcode < 0:
        try:
            how = f"killed by signal {signal.Signals(-exitcode).name}"
        except ValueError:
            how = f"killed by signal {-exitcode}"
    else:
        how = f"exit status {exitcode}"
    return _failed_row(job, f"worker died ({how}) while solving this block")


def _execute_local(todo: list[tuple[int, tuple[Any, ...]]], n_jobs: int, runner: Callable[..., dict[str, Any]],
                   done: Callable[[int], None]) -> dict[int, dict[str, Any]]:
    """Run the tasks on ``n_jobs`` worker processes, one block at a time each; a worker that
    dies is that block's failure row and is replaced."""
    from multiprocessing.connection import wait

    out: dict[int, dict[str, Any]] = {}
    if not todo:
        return out
    ctx = _context()
    pending = deque(todo)
    workers: list[_Worker] = []
    try:
        while pending or any(w.task for w in workers):
            while pending and len(workers) < min(n_jobs, len(todo)):
                workers.append(_Worker(ctx))
            for w in list(workers):
                if w.task is None and pending:
                    index, args = pending[0]
                    try:
                        w.conn.send((index, runner, args))
                    except OSError:  # died while idle: the block did not start; a new worker
                        w.stop()
                        workers.remove(w)
                        continue
                    pending.popleft()
                    w.task = (index, args[0])
            busy = [(w, w.task) for w in workers if w.task]
            ready = set(wait([w.conn for w, _ in busy] + [w.proc.sentinel for w, _ in busy],
                             timeout=0.25))
            for w, (index, job) in busy:
                if w.conn in ready or w.proc.sentinel in ready:
                    broken = False
                    reply: tuple[int, dict[str, Any]] | None = None  # what _worker_main sends
                    try:
                        if w.conn.poll():
                            reply = w.conn.recv()
                    except (EOFError, OSError):  # the worker's end is closed: it is dying
                        broken = True
                    if reply is not None and reply[0] == index:
                        out[index] = reply[1]
                        w.task = None
                    elif broken or not w.proc.is_alive() or w.proc.sentinel in ready:
                        w.proc.join(timeout=5)
                        if w.proc.is_alive():
                            w.proc.kill()
                            w.proc.join(timeout=5)
                        out[index] = _died(job, w.proc.exitcode)
                        w.task = None
                        w.conn.close()
                        workers.remove(w)
            done(len(out))
    finally:
        for w in workers:
            w.stop()
    return out


def _execute_dask(todo: list[tuple[int, tuple[Any, ...]]], scheduler: str, runner: Callable[..., dict[str, Any]],
                  done: Callable[[int], None]) -> dict[int, dict[str, Any]]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise InputError("--scheduler needs Dask (the package distributed), which is not installed "
                         f"in this Python ({sys.executable}): `pip install 'dask[distributed]'` (in a "
                         "clone of postcal: `pip install -e '.[dask]'`)") from None
    out: dict[int, dict[str, Any]] = {}
    if not todo:
        return out
    try:
        client = Client(scheduler, timeout="3s")  # type: ignore[no-untyped-call]  # distributed: no annotations
    except (OSError, TimeoutError) as exc:
        raise InputError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    try:
        futures = {client.submit(runner, *args, pure=False): (i, args[0]) for i, args in todo}
        for fut in as_completed(futures):  # type: ignore[no-untyped-call]  # distributed: no annotations
            index, job = futures[fut]
            try:
                out[index] = fut.result()
            except Exception as exc:  # KilledWorker and the like: this block only
                died = type(exc).__name__ == "KilledWorker"
                out[index] = _failed_row(job, "worker died (Dask KilledWorker)" if died else
                                         f"internal error: {type(exc).__name__}: {exc}",
                                         "failed" if died else "error")
            done(len(out))
    finally:
        client.close()  # type: ignore[no-untyped-call]  # distributed: no annotations
    return out


# -- the summary -----------------------------------------------------------------------------

FIRST = ["block", "status", "models", "tie_pairs", "sigma0"]
RMS = [f"rms_{k}_{when}" for when in ("before", "after") for k in "xyz"]
_P_ORDER = ("pa", "pb", "pd", "ps")


def _param_order(name: str) -> tuple[Any, ...]:
    if name in RO_NAMES:
        return (0, RO_NAMES.index(name), "")
    kind = _P_ORDER.index(name[:2]) if name[:2] in _P_ORDER else len(_P_ORDER)
    return (1 + kind, 0, name[2:])


def _decimals_sig(x: float, digits: int) -> int:
    """Decimals that leave ``digits`` significant digits of x (at least 0)."""
    if not np.isfinite(x) or x == 0:
        return digits
    return max(0, digits - 1 - math.floor(math.log10(abs(x))))


def _decimals_sd(sd: float) -> int:
    """Decimals of a value with standard deviation ``sd``: two significant digits of the sd."""
    return _decimals_sig(sd, 2) if np.isfinite(sd) and sd > 0 else 6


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
        block, status, models, tie_pairs, sigma0 (3 significant digits),
        rms_{x,y,z}_{before,after}_mm (3 significant digits), every estimated parameter as
        ``<name>_<unit>`` and ``<name>_sd_<unit>`` (two significant digits of the sd),
        message, seconds (0.01 s).
    """
    scale_angle = ANGLE_UNITS[angle_unit]
    params = sorted({k for r in rows for k in r if k + "_sd" in r}, key=_param_order)
    out = []
    for r in rows:
        o: dict[str, Any] = {"block": r["block"], "status": r["status"]}
        o["models"] = r.get("models", pd.NA)
        o["tie_pairs"] = r.get("tie_pairs", pd.NA)
        s0 = r.get("sigma0", np.nan)
        o["sigma0"] = _round(s0, _decimals_sig(s0, 3))
        for c in RMS:
            mm = 1000.0 * r.get(c, np.nan) if r.get(c) is not None else np.nan
            o[f"{c}_mm"] = _round(mm, _decimals_sig(mm, 3))
        for name in params:
            unit = angle_unit if unit_of(name) == "rad" else unit_of(name)
            scale = scale_angle if unit_of(name) == "rad" else 1.0
            v, sd = r.get(name), r.get(name + "_sd")
            v = np.nan if v is None else v * scale
            sd = np.nan if sd is None else sd * scale
            d = _decimals_sd(sd)
            o[f"{name}_{unit}"] = _round(v, d)
            o[f"{name}_sd_{unit}"] = _round(sd, d)
        o["message"] = r.get("message", "")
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
        ("sigma0", [_cell(v, 3) for v in table["sigma0"]]),
        ("RMS z mm", [_cell(v, 1) for v in table["rms_z_before_mm"]]),
        ("after", [_cell(v, 1) for v in table["rms_z_after_mm"]]),
        ("s", [_cell(v, 2) for v in table["seconds"]]),
    ]
    params = []
    for head, vc, sc in _param_columns(table):
        cells = []
        for v, sd in zip(table[vc], table[sc]):
            if pd.isna(v):
                cells.append("-")
            else:
                d = _decimals_sd(sd if not pd.isna(sd) else np.nan)
                cells.append(f"{v:.{d}f} +- {_cell(sd, d)}")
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
    bad = table[table["status"].isin(["failed", "error"])]
    if len(bad):
        lines += ["", f"{len(bad)} block(s) failed:"]
        for _, r in bad.iterrows():
            lines += textwrap.wrap(f"{r['block']}: {r['message']}", width, initial_indent="  ",
                                   subsequent_indent="    ", break_long_words=True)
    return "\n".join(lines)


def counts(table: pd.DataFrame) -> dict[str, int]:
    """Blocks by status: ok, skipped, failed (input or computation, worker died), error
    (internal)."""
    return {s: int((table["status"] == s).sum()) for s in ("ok", "skipped", "failed", "error")}
