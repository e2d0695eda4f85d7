"""THE atomic writer: :func:`atomic_write` is postcal's one writer of output files.

A regular file is written to a hidden temporary file beside the target
(``.NAME.PID-XXXX.tmp``) and renamed onto it.  Inside an active output plan
(:class:`postcal.io.outputs.OutputPlan`, registered in :data:`PLANS`) every write is staged: only
when the plan's block ends without error are all temporaries moved onto their targets
(:func:`place`); on an error every temporary is removed, so a failed run leaves neither
outputs nor temporaries.  Without ``--force`` the move is a hard link that fails if the target
exists: a file that another run created after the check is never replaced, the links made so
far are undone and the run exits 2 saying so.
SIGTERM and SIGINT remove the registered temporaries and staging folders of the process they
reach (a forked child does not inherit its parent's), end its registered workers and exit with
status 128 + signal number; temporaries of a process killed by SIGKILL are removed by the next
write to the same target.  Standard output (``-``), FIFOs and character devices (``/dev/null``)
are written directly, never replaced by a regular file, and before the files of the plan.

Every failure to write is a postcal error (:func:`write_error`): a closed pipe, a full device,
a quota or a file-size limit exit 1, a path the user must change (permissions, a read-only file
system) exits 2; the files that were there before are unchanged.
"""

from __future__ import annotations

import contextlib
import errno
import io
import os
import shutil
import signal
import stat
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import IO, TYPE_CHECKING, Any, Protocol, cast

from ..errors import ComputationError, InputError, PostcalError

Writer = Callable[[IO[bytes]], object]  # what it returns is ignored (e.g. a lambda of handle.write)
if TYPE_CHECKING:  # what signal.signal takes and gives back
    _Handler = Callable[[int, FrameType | None], object] | int | signal.Handlers | None

TEMPS: set[str] = set()  # temporaries of this process not yet renamed: removed on a signal


class Stager(Protocol):
    """What :func:`atomic_write` needs of an active plan (:class:`postcal.io.outputs.OutputPlan`)."""

    def stage(self, tmp: str, target: str) -> None: ...

    def defer(self, target: str, write: Writer) -> None: ...


class _Plans(threading.local):
    """The plans of one thread whose writes are staged (innermost last): per thread, so that
    blocks solved in threads of one process (a Dask worker) never stage into each other's."""

    def __init__(self) -> None:
        self.stack: list[Stager] = []


PLANS = _Plans()


class BrokenOutput(ComputationError):
    """The reader of an output (a pipe) went away before everything was written."""


class CreatedMeanwhile(InputError):
    """Without ``--force``: an output appeared after the plan's check (another run made it)."""



@dataclass(frozen=True)
class Staged:
    """A temporary file (or staging folder) waiting for the commit of its plan."""

    tmp: str
    target: str
    folder: bool = False  # a staging folder: its files go into the folder ``target``
    whole: bool = False  # the staging folder replaces ``target`` as a whole


def is_special(path: str) -> bool:
    """A FIFO or character device: written into directly."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return stat.S_ISFIFO(mode) or stat.S_ISCHR(mode)



# --- writing -------------------------------------------------------------------------------------

# errors of a path the user must change (exit 2); any other error while writing is exit 1
_PATH_ERRORS = frozenset({errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOENT, errno.ENOTDIR,
                          errno.EISDIR, errno.ENAMETOOLONG, errno.ELOOP, errno.EXDEV})
_REASONS = {errno.ENOSPC: "no space left on the device",
            errno.EDQUOT: "the disk quota is exceeded",
            errno.EFBIG: "the file would exceed the file-size limit (ulimit -f) or the largest "
                         "file the file system holds"}
UNCHANGED = "nothing was written (an earlier file of that name is unchanged)"


def write_error(exc: OSError, name: str, outcome: str = UNCHANGED) -> PostcalError:
    """The error to report for ``exc``, raised while writing the output ``name``.

    A closed pipe is a :class:`BrokenOutput`; a path the user must change (no permission, a
    read-only file system, a missing folder) an :class:`InputError` (exit 2); anything else (a
    full device, a quota, a file-size limit, an I/O error) a :class:`ComputationError` (exit 1).
    ``outcome`` says what became of the output.
    """
    if isinstance(exc, BrokenPipeError) or exc.errno == errno.EPIPE:
        return BrokenOutput(f"{name}: the reader closed the pipe before the output was complete; "
                            "the output is cut")
    reason = _REASONS.get(exc.errno or 0) or exc.strerror or str(exc)
    if exc.errno in _PATH_ERRORS:
        return InputError(f"{name}: cannot write ({reason}); choose another path")
    return ComputationError(f"{name}: cannot write: {reason}; {outcome}")


def atomic_write(path: str | os.PathLike[str], write: Writer) -> None:
    """Write through ``write(handle)`` so that ``path`` is either complete or untouched.

    ``-`` is standard output; a FIFO or character device is written directly.  A regular file
    is written to a temporary beside it and renamed; inside an active :class:`OutputPlan` the
    rename waits for the end of the plan (and, without ``force``, never replaces a file that
    appeared meanwhile).  This is postcal's only writer of output files.

    Raises
    ------
    InputError
        A path the user must change (no permission, read-only, missing folder).
    ComputationError
        Any other failure to write (a full device, a quota, a file-size limit; a closed pipe
        is a :class:`BrokenOutput`); the target is untouched.
    """
    plan = PLANS.stack[-1] if PLANS.stack else None
    target = str(path)
    if target != "-":
        target = os.path.realpath(target)  # through a symlink: the link keeps pointing there
    if target == "-" or is_special(target):
        if plan is not None:
            plan.defer(target, write)
        else:
            write_direct(target, write)
        return
    p = Path(target)
    remove_stale(p.parent, p.name)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.{os.getpid()}-", suffix=".tmp", dir=p.parent)
    except OSError as exc:
        raise write_error(exc, str(path)) from None
    TEMPS.add(tmp)
    standalone = plan is None
    if standalone:
        install_handlers()
    try:
        try:
            with os.fdopen(fd, "wb") as handle:  # buffered: a short write is written on
                write(handle)
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; an output is an ordinary file
        except OSError as exc:
            raise write_error(exc, str(path)) from None
        if plan is not None:
            plan.stage(tmp, target)
        else:
            place([Staged(tmp, target)], force=True)  # a standalone write replaces
    except BaseException:
        remove_temp(tmp)
        raise
    finally:
        if standalone:
            restore_handlers()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def place(items: list[Staged], force: bool) -> None:
    """Move staged temporaries onto their targets: all of them or none.

    With ``force`` each is renamed over its target.  Without, each is hard-linked to its
    target, which fails if the target exists (another run created it after the plan's check);
    then the links made so far are removed again and :class:`InputError` says so.  On a file
    system without hard links the name is claimed with ``O_EXCL`` and renamed onto.  A staging
    folder gives its files (the folder is created if needed) or, ``whole``, replaces its target.
    """
    moves: list[tuple[str, str]] = []
    wholes: list[Staged] = []
    made: list[str] = []  # folders created here
    placed: list[tuple[str, int]] = []  # (target, inode) linked here: undone on a failure
    try:
        for item in items:
            if not item.folder:
                moves.append((item.tmp, item.target))
            elif item.whole:
                wholes.append(item)
            else:
                if not os.path.isdir(item.target):
                    with contextlib.suppress(FileExistsError):  # appeared meanwhile: files checked
                        os.mkdir(item.target)
                        made.append(item.target)
                moves += [(os.path.join(item.tmp, n), os.path.join(item.target, n))
                          for n in sorted(os.listdir(item.tmp))]
        for tmp, target in moves:
            try:
                if force:
                    os.replace(tmp, target)
                else:
                    placed.append((target, os.stat(tmp).st_ino))
                    _link_new(tmp, target)
            except OSError as exc:
                if not force and isinstance(exc, FileExistsError):
                    placed.pop()
                    raise CreatedMeanwhile(f"{target}: another process created this file while postcal "
                                     "was running (two runs writing the same output?); it was not "
                                     "replaced and this run wrote none of its outputs; use --force "
                                     "to replace it, or choose another name") from None
                raise write_error(exc, target, "no output of this run was written") from None
        for item in wholes:
            _swap_folder(item.tmp, item.target)
    except BaseException:
        for target, ino in reversed(placed):
            with contextlib.suppress(OSError):
                if os.stat(target).st_ino == ino:  # ours: the link to our temporary
                    os.unlink(target)
        for folder in reversed(made):
            with contextlib.suppress(OSError):
                os.rmdir(folder)
        raise
    finally:
        for item in items:
            remove_temp(item.tmp)  # after a link (or a rename: nothing left) and any failure
        for tmp, _ in moves:
            remove_temp(tmp)


def _link_new(tmp: str, target: str) -> None:
    """``tmp`` also as ``target``, which must not exist (FileExistsError if it does)."""
    try:
        os.link(tmp, target)
        return
    except FileExistsError:
        raise
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EMLINK,
                             errno.ENOSYS, errno.EXDEV):
            raise
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)  # no hard links: claim it
    os.close(fd)
    os.replace(tmp, target)


def _swap_folder(stage: str, target: str) -> None:
    """The staging folder ``stage`` in place of the folder ``target`` (the old one removed)."""
    os.chmod(stage, 0o777 & ~_umask())  # mkdtemp makes 0700
    old = os.path.join(os.path.dirname(target), f".{os.path.basename(target)}.{os.getpid()}-old.tmp")
    remove_temp(old)
    moved = False
    if os.path.lexists(target):
        TEMPS.add(old)
        os.replace(target, old)
        moved = True
    try:
        os.replace(stage, target)
    except BaseException:
        if moved:
            os.replace(old, target)
            TEMPS.discard(old)
        raise
    remove_temp(old)


class _Whole:
    """A writer over a raw stream (unbuffered standard output: ``PYTHONUNBUFFERED``) that writes
    on after a short write instead of dropping the rest."""

    def __init__(self, raw: IO[bytes]) -> None:
        self.raw = raw

    def write(self, data: bytes) -> int:
        view = memoryview(data).cast("B")
        done = 0
        while done < len(view):
            n = self.raw.write(view[done:])
            if n is None:  # a non-blocking stream that is full: wait until it takes more
                import select

                select.select([], [self.raw], [])
                continue
            if n <= 0:
                raise OSError(errno.EIO, "the stream took no more bytes")
            done += n
        return done

    def __getattr__(self, name: str) -> object:
        return getattr(self.raw, name)


def write_direct(target: str, write: Writer) -> None:
    """Standard output, a FIFO or a device; a closed pipe is a :class:`BrokenOutput`, any other
    failure (a full device) a :class:`ComputationError`: the output is cut."""
    name = "standard output" if target == "-" else target
    try:
        if target == "-":
            sys.stdout.flush()  # what was printed before comes first
            out = sys.stdout.buffer
            write(cast(IO[bytes], _Whole(cast(IO[bytes], out))) if isinstance(out, io.RawIOBase)
                  else out)
            out.flush()
        else:
            with open(target, "wb") as handle:
                write(handle)
    except OSError as exc:
        if target == "-":
            silence_stdout()
        raise write_error(exc, name, "the output is cut") from None


class _Stdout(io.FileIO):
    """The file under :func:`checked_stdout`: a failed write is a postcal error, and standard
    output is silenced after it (nothing more to say there; the final flush stays quiet)."""

    def write(self, data: Any) -> int:
        try:
            return super().write(data)
        except OSError as exc:
            silence_stdout()
            raise write_error(exc, "standard output", "the output is cut") from None


def checked_stdout() -> None:
    """Standard output through a buffer that writes every byte or fails (also unbuffered:
    ``PYTHONUNBUFFERED`` gives a raw stream whose short writes the text layer drops), and whose
    failures (a closed pipe, a full device) are postcal errors.  Only for a real file
    descriptor; a captured stream (tests) is left alone."""
    out = sys.stdout
    buffer = getattr(out, "buffer", None)
    if isinstance(getattr(buffer, "raw", None), _Stdout):
        return
    try:
        fd = out.fileno()
    except (AttributeError, OSError, ValueError):
        return
    out.flush()
    stream = io.BufferedWriter(_Stdout(fd, "wb", closefd=False))
    sys.stdout = io.TextIOWrapper(stream, encoding=out.encoding, errors=out.errors,
                                  line_buffering=True)


def silence_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so that the final flush stays quiet."""
    with contextlib.suppress(OSError, ValueError, AttributeError, io.UnsupportedOperation):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


def remove_temp(path: str) -> None:
    """A temporary file or staging folder (gone already: nothing to do)."""
    with contextlib.suppress(OSError):
        if os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path, ignore_errors=True)
        else:
            os.unlink(path)
    TEMPS.discard(path)


def remove_stale(folder: Path, name: str) -> None:
    """Temporaries of ``name`` in ``folder`` left by a process that no longer runs (killed by
    SIGKILL): files and staging folders."""
    try:
        candidates = list(folder.glob(f".{name}.*-*.tmp"))
    except OSError:
        return
    for c in candidates:
        pid = c.name[len(name) + 2:].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not pid_alive(int(pid)):
            remove_temp(str(c))


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` runs (also when it belongs to someone else); a zombie (killed,
    not yet reaped: its temporaries are stale) does not."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        pass  # exists, owned by someone else
    try:  # Linux: the state after the command name in /proc/PID/stat
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[-1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


# --- signals -------------------------------------------------------------------------------------

_SIGNALS = (signal.SIGTERM, signal.SIGINT)
_saved: list[dict[signal.Signals, _Handler]] = []
_CHILDREN: set[int] = set()  # worker processes of this process: killed on a signal


def track_child(pid: int, alive: bool = True) -> None:
    """Register (``alive``) or forget a worker process that a signal must end with this one
    (the figure workers: otherwise they would draw on into a removed staging folder)."""
    if alive:
        _CHILDREN.add(pid)
    else:
        _CHILDREN.discard(pid)


def _forget_parent_state() -> None:
    """In a forked child: the parent's temporaries, plans and workers are the parent's.

    A child inherits :data:`TEMPS` and the SIGTERM handler; without this, a worker that
    ends by a signal (the figures of ``--plots``) would remove the outputs its parent has
    staged, and a write of the child would be staged in a plan that it never commits."""
    TEMPS.clear()
    PLANS.stack.clear()
    _CHILDREN.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_parent_state)


def _on_signal(signum: int, frame: object) -> None:
    for pid in list(_CHILDREN):
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    for tmp in list(TEMPS):
        remove_temp(tmp)
    os._exit(128 + signum)  # immediately: the temporaries are gone, nothing else to keep


def install_handlers() -> None:
    if threading.current_thread() is not threading.main_thread():
        _saved.append({})
        return
    saved: dict[signal.Signals, _Handler] = {}
    for s in _SIGNALS:
        with contextlib.suppress(ValueError, OSError):
            saved[s] = signal.signal(s, _on_signal)
    _saved.append(saved)


def restore_handlers() -> None:
    if not _saved:
        return
    for s, handler in _saved.pop().items():
        with contextlib.suppress(ValueError, OSError, TypeError):
            signal.signal(s, handler)


@contextlib.contextmanager
def no_plan() -> Iterator[None]:
    """Writes inside are immediate even within a plan (e.g. files that are read back at once)."""
    saved = list(PLANS.stack)
    PLANS.stack.clear()
    try:
        yield
    finally:
        PLANS.stack[:] = saved



__all__ = ["PLANS", "TEMPS", "BrokenOutput", "CreatedMeanwhile", "Stager", "Staged", "Writer",
           "atomic_write", "checked_stdout", "install_handlers", "is_special", "no_plan",
           "pid_alive", "place", "remove_stale", "remove_temp", "restore_handlers",
           "silence_stdout", "track_child", "write_direct", "write_error"]
