"""The blocks of a batch (``postcal batch``): discovery, output folder names, the check of the
outputs before any work, and the job key that ``--resume`` compares.

A block is a file (``name.csv``) or a folder holding ``block.csv`` and optionally
``postcal.yaml`` (overlaid on the common configuration) and ``control.csv``.  Its name (the
folder name or the file's stem) names its output folder ``<out>/<name>/``; a name that could
leave ``--out`` or hide there (``..`` from ``...csv``, ``.`` from ``..csv``, any name starting
with a dot, control characters) names it by a slug and a hash instead (:func:`folder_name`);
two blocks of one batch with the same output folder are a usage error, so that a name never
depends on the order of the arguments.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import __version__
from ..errors import InputError

OUTPUTS = ("corrected.csv", "report.json")
FIGURES = "figures"  # the folder of --plots in a block's output folder
JOB_FILE = "job.json"
SUMMARY = "summary.csv"
# version of job.json, the job key and the outputs; bump when one changes (2: the outputs of
# postcal solve: rows of rejected tie pairs flagged, report.json with uncorrected_rows)
JOB_FORMAT = 2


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


def sha256_file(path: str | os.PathLike[str]) -> str:
    """The SHA-256 of a file's content (hexadecimal), read in pieces of 1 MiB."""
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
        return sha256_file(path) if path else None

    parts = {"job_format": JOB_FORMAT, "postcal": __version__, "method": method,
             "overrides": overrides or {}, "plots": bool(plots),
             "block.csv": content(job.block), "postcal.yaml": content(job.config),
             "control.csv": content(job.control), "common_config": content(common_config)}
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


