"""The output plan of a command: every output checked before any work, written atomically, and
committed together.

A command lists its inputs and its outputs in an :class:`OutputPlan`.  :meth:`OutputPlan.check`
runs before anything is read or computed and refuses, with a message naming the option:

* an output that is an input (same path, a symlink to it, or a hard link: the same
  ``st_dev``/``st_ino``), or the same file as another output in another spelling;
* an existing file without ``--force``, a folder where a file is expected (or the reverse);
* a missing or unwritable target folder (probed by creating a file there, which also catches
  read-only file systems and works for root).

Inside ``with plan:`` every :func:`atomic_write` is staged: the data go to a hidden temporary
file beside the target (``.NAME.PID-XXXX.tmp``), and only when the block ends without error are
all temporaries renamed onto their targets; on an error every temporary is removed, so a failed
run leaves neither outputs nor temporaries.  SIGTERM and SIGINT remove the registered
temporaries of the process they reach (a forked child does not inherit its parent's) and exit
with status 128 + signal number; temporaries of a process killed by SIGKILL
are removed by the next write to the same target.  Standard output (``-``), FIFOs and character
devices (``/dev/null``) are written directly, never replaced by a regular file.
"""

from __future__ import annotations

import contextlib
import errno
import io
import os
import signal
import stat
import sys
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType, TracebackType
from typing import IO, TYPE_CHECKING

from .errors import ComputationError, InputError

Writer = Callable[[IO[bytes]], object]  # what it returns is ignored (e.g. a lambda of handle.write)
if TYPE_CHECKING:  # what signal.signal takes and gives back
    _Handler = Callable[[int, FrameType | None], object] | int | signal.Handlers | None

# what --plots and postcal report write (postcal.figures): an existing one needs --force
FIGURE_NAMES = ("report.html", "parameters.png", "correlations.png", "check_points.png",
                "control_points.png", "vectors_before.png", "vectors_after.png",
                "histograms_block.png", "deformation_block.png")
FIGURE_PATTERNS = ("histograms_strip_*.png", "deformation_strip_*.png")

_TEMPS: set[str] = set()  # temporaries of this process not yet renamed: removed on a signal
_ACTIVE: list[OutputPlan] = []  # the plan whose writes are staged (innermost last)


class BrokenOutput(ComputationError):
    """The reader of an output (a pipe) went away before everything was written."""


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
    _pending: list[tuple[str, str]] = field(default_factory=list)  # (temporary, target)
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
            special = ident is not None and _is_special(t.path)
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
        _ACTIVE.append(self)
        _install_handlers()
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        _ACTIVE.remove(self)
        try:
            if exc is None:
                self._commit()
            else:
                self._abandon()
        finally:
            _restore_handlers()

    @contextlib.contextmanager
    def immediate_dir(self, folder: str | os.PathLike[str]) -> Iterator[None]:
        """Writes into ``folder`` happen at once (files read back while writing, e.g. the
        figures embedded in report.html); what they create is removed if the run fails."""
        p = Path(folder)
        existed = p.is_dir()
        before = {q.name for q in p.iterdir()} if existed else set()
        _ACTIVE.remove(self)
        try:
            yield
        except BaseException:
            if p.is_dir():
                for q in p.iterdir():
                    if q.name not in before:
                        self._created.append(q)
                if not existed:
                    self._created.insert(0, p)
            raise
        else:
            if not existed:
                self._created.insert(0, p)
            self._created.extend(q for q in p.iterdir() if q.name not in before)
        finally:
            _ACTIVE.append(self)

    def dir_created(self, path: Path) -> None:
        """Note a file or folder that a dir output created (removed again if the run fails)."""
        self._created.append(path)

    def stage(self, tmp: str, target: str) -> None:
        self._pending.append((tmp, target))

    def defer(self, target: str, write: Writer) -> None:
        self._deferred.append((target, write))

    def _commit(self) -> None:
        try:
            for tmp, target in self._pending:
                os.replace(tmp, target)
                _TEMPS.discard(tmp)
        except BaseException:
            self._abandon()
            raise
        self._pending.clear()
        self._created.clear()
        deferred, self._deferred = self._deferred, []
        for target, write in deferred:
            _write_direct(target, write)

    def _abandon(self) -> None:
        for tmp, _ in self._pending:
            _remove(tmp)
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


def _is_special(path: str) -> bool:
    """A FIFO or character device: written into directly."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return stat.S_ISFIFO(mode) or stat.S_ISCHR(mode)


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
    _remove(probe)


# --- writing -------------------------------------------------------------------------------------


def atomic_write(path: str | os.PathLike[str], write: Writer) -> None:
    """Write through ``write(handle)`` so that ``path`` is either complete or untouched.

    ``-`` is standard output; a FIFO or character device is written directly.  A regular file
    is written to a temporary beside it and renamed; inside an active :class:`OutputPlan` the
    rename waits for the end of the plan.
    """
    plan = _ACTIVE[-1] if _ACTIVE else None
    target = str(path)
    if target != "-":
        target = os.path.realpath(target)  # through a symlink: the link keeps pointing there
    if target == "-" or _is_special(target):
        if plan is not None:
            plan.defer(target, write)
        else:
            _write_direct(target, write)
        return
    p = Path(target)
    _remove_stale(p)
    prefix = f".{p.name}.{os.getpid()}-"
    try:
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=p.parent)
    except OSError as exc:
        raise InputError(f"{path}: cannot write in {p.parent} ({exc.strerror or exc})") from None
    _TEMPS.add(tmp)
    standalone = plan is None
    if standalone:
        _install_handlers()
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; an output is an ordinary file
        if plan is not None:
            plan.stage(tmp, target)
        else:
            os.replace(tmp, target)
            _TEMPS.discard(tmp)
    except BaseException as exc:
        _remove(tmp)
        if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
            raise ComputationError(f"{path}: no space left on the device; nothing was "
                                   "written") from None
        raise
    finally:
        if standalone:
            _restore_handlers()


def _write_direct(target: str, write: Writer) -> None:
    """Standard output, a FIFO or a device; a closed pipe is a :class:`BrokenOutput`."""
    name = "standard output" if target == "-" else target
    try:
        if target == "-":
            out = sys.stdout.buffer
            write(out)
            out.flush()
        else:
            with open(target, "wb") as handle:
                write(handle)
    except BrokenPipeError:
        silence_stdout()
        raise BrokenOutput(f"{name}: the reader closed the pipe before the output was complete; "
                           "the output is cut") from None


def silence_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so that the final flush stays quiet."""
    with contextlib.suppress(OSError, ValueError, AttributeError, io.UnsupportedOperation):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


def _remove(path: str) -> None:
    with contextlib.suppress(OSError):
        os.unlink(path)
    _TEMPS.discard(path)


def _remove_stale(p: Path) -> None:
    """Temporaries of ``p`` left by a process that no longer runs (killed by SIGKILL)."""
    try:
        candidates = list(p.parent.glob(f".{p.name}.*-*.tmp"))
    except OSError:
        return
    for c in candidates:
        pid = c.name[len(p.name) + 2:].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not pid_alive(int(pid)):
            with contextlib.suppress(OSError):
                c.unlink()


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (also when it belongs to someone else)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # exists, owned by someone else
    return True


# --- signals -------------------------------------------------------------------------------------

_SIGNALS = (signal.SIGTERM, signal.SIGINT)
_saved: list[dict[signal.Signals, _Handler]] = []


def _forget_parent_temporaries() -> None:
    """In a forked child: the parent's temporaries are the parent's to rename or remove.

    A child inherits :data:`_TEMPS` and the SIGTERM handler; without this, a worker that a
    pool ends with SIGTERM (the figures of ``--plots``) would remove the outputs its parent
    has staged."""
    _TEMPS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_parent_temporaries)


def _on_signal(signum: int, frame: object) -> None:
    for tmp in list(_TEMPS):
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    os._exit(128 + signum)  # immediately: the temporaries are gone, nothing else to keep


def _install_handlers() -> None:
    if threading.current_thread() is not threading.main_thread():
        _saved.append({})
        return
    saved: dict[signal.Signals, _Handler] = {}
    for s in _SIGNALS:
        with contextlib.suppress(ValueError, OSError):
            saved[s] = signal.signal(s, _on_signal)
    _saved.append(saved)


def _restore_handlers() -> None:
    if not _saved:
        return
    for s, handler in _saved.pop().items():
        with contextlib.suppress(ValueError, OSError, TypeError):
            signal.signal(s, handler)


@contextlib.contextmanager
def no_plan() -> Iterator[None]:
    """Writes inside are immediate even within a plan (e.g. files that are read back at once)."""
    saved = list(_ACTIVE)
    _ACTIVE.clear()
    try:
        yield
    finally:
        _ACTIVE[:] = saved


__all__ = ["OutputPlan", "atomic_write", "BrokenOutput", "silence_stdout", "no_plan"]
