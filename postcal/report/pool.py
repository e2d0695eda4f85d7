"""The fork-worker pool that draws the figures of ``postcal report`` (two workers at most).

:func:`draw_all` draws each figure job into its PNG and yields the numbers it drew, in order:
in two forked workers when there are :data:`PARALLEL_FROM` figures or more, else here (the
PNG bytes are the same either way).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import select
import signal
import threading
from collections.abc import Callable, Generator, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ComputationError
from ..io.atomic import atomic_write, track_child
from .plots import DPI, require_matplotlib

if TYPE_CHECKING:
    from .plots import Drawing

_JOBS: list[tuple[Path, Callable[[], Drawing]]] = []  # (path, make) of the figures being rendered (forked workers)
PARALLEL_FROM = 8  # figures; fewer are drawn in this process


def draw_all(jobs: Iterable[tuple[Path, Callable[[], Drawing]]]
             ) -> Generator[dict[str, Any], None, None]:
    """Draw each job ``(path, make)``: ``make()`` gives the figure and its numbers, the figure
    goes to ``path`` (PNG); the numbers of each figure in the order of the jobs.  One drawing
    at a time (the jobs are module state, which the forked workers inherit)."""
    global _JOBS
    _JOBS = list(jobs)
    try:
        yield from _map_jobs(len(_JOBS))
    finally:
        _JOBS = []


def _draw(i: int) -> dict[str, Any]:
    """Draw figure ``i`` of :data:`_JOBS` into its PNG; the numbers it drew."""
    plt = require_matplotlib()
    path, make = _JOBS[i]
    fig, data = make()
    atomic_write(path, lambda h: fig.savefig(h, format="png", dpi=DPI))
    plt.close(fig)
    return data


def _map_jobs(n: int) -> Iterator[dict[str, Any]]:
    """The figures in order, drawn by two forked workers when there are many and the machine
    has two cores (the PNG bytes do not depend on it), else here.

    Only a process with a single thread forks: a fork copies the locks other threads hold, and
    a child that needs one of them waits for ever (seen in the test suite, where earlier tests
    leave threads behind); ``postcal report`` itself runs one thread."""
    workers = min(2, os.cpu_count() or 1)
    if n < PARALLEL_FROM or workers < 2 or not hasattr(os, "fork") or threading.active_count() > 1:
        yield from map(_draw, range(n))
        return
    yield from _forked(n, workers)


def _forked(n: int, workers: int) -> Iterator[dict[str, Any]]:
    """:func:`_draw` of 0 .. n-1 in ``workers`` forked processes, results in order.

    Not multiprocessing's Pool: its end sent SIGTERM to the workers, which had inherited the
    output plan's SIGTERM handler (a Python function, run only between bytecodes); a worker
    that had just looped back to wait for a task got the signal before it blocked on the
    task queue's semaphore (held for ever by the terminating parent), so the handler never ran,
    the worker never ended, and the parent waited for it for ever (about 1 run in 50).  Here
    each worker restores the default signal actions, takes one figure index at a time over a
    pipe and sends back its numbers; the parent gives out the next index as a result comes in,
    and at the end (or on an error) ends the workers by SIGKILL, which cannot be held off, and
    reaps them.  The workers are registered with :func:`postcal.io.outputs.track_child`, so that
    a SIGTERM or SIGINT of the parent ends them too.
    """
    procs: list[tuple[int, int, int]] = []  # (pid, task pipe, result pipe) of each worker
    try:
        for _ in range(workers):
            task_r, task_w = os.pipe()
            result_r, result_w = os.pipe()
            pid = os.fork()
            if pid == 0:  # the worker: never returns
                code = 0
                try:
                    for s in (signal.SIGTERM, signal.SIGINT):
                        signal.signal(s, signal.SIG_DFL)
                    for fd in [task_w, result_r] + [f for _, a, b in procs for f in (a, b)]:
                        os.close(fd)
                    _serve(task_r, result_w)
                except BaseException:
                    code = 1
                finally:
                    os._exit(code)
            track_child(pid)
            procs.append((pid, task_w, result_r))
            os.close(task_r)
            os.close(result_w)
        nxt = 0
        for _, task_w, _ in procs[:n]:
            _send(task_w, nxt.to_bytes(4, "little"))
            nxt += 1
        done: dict[int, dict[str, Any]] = {}
        yielded = 0
        owner = {r: w for _, w, r in procs}
        while yielded < n:
            ready, _, _ = select.select(list(owner), [], [])
            for r in ready:
                kind, i, value = pickle.loads(_receive(r))
                if kind == "error":
                    raise value
                done[i] = value
                if nxt < n:
                    _send(owner[r], nxt.to_bytes(4, "little"))
                    nxt += 1
            while yielded in done:
                yield done.pop(yielded)
                yielded += 1
    finally:
        for pid, task_w, result_r in procs:
            for fd in (task_w, result_r):
                with contextlib.suppress(OSError):
                    os.close(fd)
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)
            track_child(pid, alive=False)


def _serve(task_r: int, result_w: int) -> None:
    """A figure worker: draw each index received, send back (kind, index, numbers or error)."""
    while True:
        head = _read_exactly(task_r, 4)
        if head is None:
            return
        i = int.from_bytes(head, "little")
        try:
            reply = pickle.dumps(("ok", i, _draw(i)))
        except Exception as exc:  # the parent raises it (an OSError of the write is mapped)
            try:
                reply = pickle.dumps(("error", i, exc))
            except Exception:
                reply = pickle.dumps(("error", i, RuntimeError(f"{type(exc).__name__}: {exc}")))
        _send(result_w, len(reply).to_bytes(8, "little") + reply)


def _send(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _read_exactly(fd: int, size: int) -> bytes | None:
    """``size`` bytes from a pipe; None at its end before the first byte."""
    parts: list[bytes] = []
    got = 0
    while got < size:
        chunk = os.read(fd, size - got)
        if not chunk:
            if got:
                raise EOFError("a figure worker's pipe ended inside a message")
            return None
        parts.append(chunk)
        got += len(chunk)
    return b"".join(parts)


def _receive(fd: int) -> bytes:
    """One message of a figure worker (length first); a worker that died is an error."""
    head = _read_exactly(fd, 8)
    body = None if head is None else _read_exactly(fd, int.from_bytes(head, "little"))
    if body is None:
        raise ComputationError("a figure worker ended before it sent its figure")
    return body
