"""The output plan of a command: every output checked before any work, written atomically, and
committed together.

A command lists its inputs and its outputs in an :class:`OutputPlan`.  :meth:`OutputPlan.check`
runs before anything is read or computed and refuses, with a message naming the option:

* an output that is an input (same path, a symlink to it, or a hard link: the same
  ``st_dev``/``st_ino``), or the same file as another output in another spelling;
* an existing file without ``--force``, a folder where a file is expected (or the reverse);
* a missing or unwritable target folder (probed by creating a file there, which also catches
  read-only file systems and works for root).

The plan writes through the atomic writer (:mod:`postcal.io.atomic`, see there for the staging,
the signals and the errors).  Inside ``with plan:`` every write is staged and committed
together when the block ends without error; on an error every temporary is removed.  The files
of a folder output (the figures) are drawn into a hidden staging folder
(:meth:`OutputPlan.staged_dir`) and moved the same way.  :func:`check_writable` checks one output.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

from ..errors import InputError
from .atomic import (
    PLANS,
    TEMPS,
    Staged,
    Writer,
    install_handlers,
    is_special,
    place,
    remove_stale,
    remove_temp,
    restore_handlers,
    write_direct,
    write_error,
)

# what --plots and postcal report write (postcal.report.figures): an existing one needs --force
FIGURE_NAMES = ("report.html", "parameters.png", "correlations.png", "check_points.png",
                "control_points.png", "vectors_before.png", "vectors_after.png",
                "histograms_block.png", "deformation_block.png")
FIGURE_PATTERNS = ("histograms_strip_*.png", "deformation_strip_*.png")


@dataclass
class _Target:
    option: str  # "-o", "--report", ... for messages
    path: str  # as given
    kind: str = "file"  # "file" or "dir"
    names: tuple[str, ...] = ()  # dir: the files it will hold, if known
    patterns: tuple[str, ...] = ()  # dir: glob patterns of files an earlier run left there


@dataclass
class OutputPlan:
    """The inputs and outputs of one command (see the module docstring).

    Parameters
    ----------
    inputs
        ``(label, path)`` of every input file ("-" or None: none); label e.g. "the block file".
    force
        Whether existing outputs may be replaced.
    """

    inputs: Iterable[tuple[str, str | os.PathLike[str] | None]] = ()
    force: bool = False
    targets: list[_Target] = field(default_factory=list)
    _pending: list[Staged] = field(default_factory=list)  # temporaries and their targets
    _deferred: list[tuple[str, Writer]] = field(default_factory=list)  # stdout, FIFO, device
    _created: list[Path] = field(default_factory=list)  # files and folders new in dir outputs

    def add(self, option: str, path: str | os.PathLike[str] | None, kind: str = "file",
            names: Iterable[str] = (), patterns: Iterable[str] = ()) -> None:
        """Register an output (None: not requested)."""
        if path is not None:
            self.targets.append(_Target(option, str(path), kind, tuple(names), tuple(patterns)))

    # --- the check -------------------------------------------------------------------------------

    def check(self) -> None:
        """Raise InputError for the first output that could lose data or fail to be written."""
        inputs = [(label, str(p)) for label, p in self.inputs if p is not None and str(p) != "-"]
        seen: list[tuple[_Target, str, tuple[int, int] | None]] = []
        stdout = [t for t in self.targets if t.path == "-"]
        if len(stdout) > 1:
            raise InputError(f"{stdout[0].option} and {stdout[1].option} both name standard "
                             "output ('-'); give one of them a file")
        for t in self.targets:
            if t.path == "-":
                continue
            real = os.path.realpath(t.path)
            ident = _identity(t.path)
            special = ident is not None and is_special(t.path)
            for label, src in inputs:
                if not special and (real == os.path.realpath(src) or
                                    (ident is not None and ident == _identity(src))):
                    raise InputError(f"{t.path}: {t.option} names {label} {src}; postcal never "
                                     "overwrites its input: choose another output name")
            for other, oreal, oident in seen:
                if not special and (real == oreal or (ident is not None and ident == oident)):
                    raise InputError(f"{t.path}: {t.option} and {other.option} ({other.path}) name "
                                     "the same file; give each output its own name")
            for other, oreal, _ in seen:  # a file among the files a folder output will write
                for folder, dreal, file, freal in ((t, real, other, oreal), (other, oreal, t, real)):
                    if folder.kind == "dir" and file.kind == "file" and \
                            os.path.dirname(freal) == dreal and _writes(folder, os.path.basename(freal)):
                        raise InputError(f"{file.path}: {file.option} names a file that "
                                         f"{folder.option} ({folder.path}) writes too; give each "
                                         "output its own name")
            seen.append((t, real, ident))
            if t.kind == "dir":
                self._check_dir(t, inputs)
            else:
                self._check_file(t, special)

    def _check_file(self, t: _Target, special: bool) -> None:
        p = Path(t.path)
        if special:
            return  # a FIFO or device is written into, not replaced: nothing is lost
        if p.is_dir():
            raise InputError(f"{p}: {t.option} names a folder; give a file name")
        if p.exists() and not self.force:
            raise InputError(f"{p}: exists already ({t.option}); use --force to replace it")
        _check_folder(Path(os.path.realpath(t.path)).parent, t)

    def _check_dir(self, t: _Target, inputs: list[tuple[str, str]]) -> None:
        p = Path(t.path)
        if p.exists() and not p.is_dir():
            raise InputError(f"{p}: {t.option} names a file, not a folder")
        if not p.exists():
            _check_folder(Path(os.path.realpath(t.path)).parent, t)
            return
        _check_folder(p, t)
        names = set(t.names) | {q.name for pat in t.patterns for q in p.glob(pat)}
        for label, src in inputs:
            if os.path.realpath(os.path.dirname(os.path.abspath(src))) == os.path.realpath(p) and \
                    Path(src).name in names:
                raise InputError(f"{p}: {t.option} would write {Path(src).name}, which is {label}; "
                                 "choose another folder")
        present = sorted(n for n in names if (p / n).exists())
        if present and not self.force:
            raise InputError(f"{p}: {t.option}: {', '.join(present[:3])}"
                             f"{' ...' if len(present) > 3 else ''} exists already in the folder; "
                             "use --force to replace")

    # --- staging ---------------------------------------------------------------------------------

    def __enter__(self) -> OutputPlan:
        PLANS.stack.append(self)
        install_handlers()
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self in PLANS.stack:
            PLANS.stack.remove(self)
        try:
            if exc is None:
                self._commit()
            else:
                self._abandon()
        finally:
            restore_handlers()

    @contextlib.contextmanager
    def staged_dir(self, folder: str | os.PathLike[str], whole: bool = False) -> Iterator[Path]:
        """A hidden staging folder for the files of the folder output ``folder``.

        Files written into it are written at once (e.g. figures that report.html reads back)
        and are moved into ``folder`` when the plan commits, each as a staged file is (without
        ``force`` never over a file that appeared meanwhile); with ``whole`` the staging folder
        replaces ``folder`` as a whole (files of an earlier run go with it).  A failure, SIGTERM
        or SIGINT removes the staging folder, so an interrupted run leaves no folder holding
        part of its figures.

        Yields
        ------
        Path
            The staging folder (``.NAME.PID-XXXX.tmp`` inside ``folder`` if it exists, else
            beside it).
        """
        target = Path(os.path.realpath(folder))
        home = target if target.is_dir() and not whole else target.parent
        remove_stale(target.parent, target.name)
        if target.is_dir():
            remove_stale(target, target.name)
        try:
            stage = tempfile.mkdtemp(prefix=f".{target.name}.{os.getpid()}-", suffix=".tmp",
                                     dir=home)
        except OSError as exc:
            raise write_error(exc, str(folder)) from None
        TEMPS.add(stage)
        active = self in PLANS.stack
        if active:
            PLANS.stack.remove(self)  # the files of the staging folder are written at once
        try:
            yield Path(stage)
        except BaseException:
            remove_temp(stage)
            raise
        finally:
            if active:
                PLANS.stack.append(self)
        self._pending.append(Staged(stage, str(target), folder=True, whole=whole))

    def dir_created(self, path: Path) -> None:
        """Note a file or folder that a dir output created (removed again if the run fails)."""
        self._created.append(path)

    def stage(self, tmp: str, target: str) -> None:
        self._pending.append(Staged(tmp, target))

    def defer(self, target: str, write: Writer) -> None:
        self._deferred.append((target, write))

    def _commit(self) -> None:
        """Standard output, FIFOs and devices first (a closed pipe or a full device then leaves
        every file untouched), then every staged file onto its target (:func:`place`)."""
        deferred, self._deferred = self._deferred, []
        try:
            for target, write in deferred:
                write_direct(target, write)
            place(self._pending, self.force)
        except BaseException:
            self._abandon()
            raise
        self._pending.clear()
        self._created.clear()

    def _abandon(self) -> None:
        for item in self._pending:
            remove_temp(item.tmp)
        self._pending.clear()
        self._deferred.clear()
        for p in reversed(self._created):
            with contextlib.suppress(OSError):
                p.rmdir() if p.is_dir() else p.unlink()
        self._created.clear()



def _writes(folder: _Target, name: str) -> bool:
    """Whether a folder output writes a file of this name."""
    import fnmatch

    return name in folder.names or any(fnmatch.fnmatch(name, p) for p in folder.patterns)


def _identity(path: str) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _check_folder(folder: Path, t: _Target) -> None:
    if not folder.is_dir():
        raise InputError(f"{t.path}: {t.option}: the folder {folder} does not exist; create it "
                         "first")
    try:  # a real probe: os.access says yes to root and knows nothing of read-only mounts
        fd, probe = tempfile.mkstemp(prefix=".postcal-probe.", dir=folder)
    except OSError as exc:
        raise InputError(f"{t.path}: {t.option}: cannot write in the folder {folder} "
                         f"({exc.strerror or exc}); choose a writable folder") from None
    os.close(fd)
    remove_temp(probe)



def check_writable(path: str | os.PathLike[str] | None, force: bool, inputs: tuple[str, ...] = ()) -> None:
    """Fail early (before any computation) if an output would replace a file or an input.

    One output; a command with several builds one :class:`~postcal.io.outputs.OutputPlan`.
    """
    plan = OutputPlan([("an input file", s) for s in inputs], force)
    plan.add("output", path)
    plan.check()



__all__ = ["FIGURE_NAMES", "FIGURE_PATTERNS", "OutputPlan", "check_writable"]
