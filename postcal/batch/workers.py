"""The workers of a batch: local worker processes (:func:`execute_local`) or a Dask cluster
(:func:`execute_dask`), each running one block at a time.

A failing block becomes a row with its message and never stops the others, and so does a worker
that dies (``worker died``): the dead worker is replaced and the batch goes on.  Workers die
with the parent (``PR_SET_PDEATHSIG`` on Linux, and a watchdog thread polling the parent
elsewhere) and use one BLAS thread, so that the outputs of a block do not depend on where, with
how many workers or in which order it ran.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from ..errors import InputError
from ..io.atomic import pid_alive
from ..threads import BLAS_ENV
from .jobs import Job

WORKER_ENV = dict.fromkeys(BLAS_ENV, "1")  # one BLAS thread per worker: the workers are the parallelism


def failed_row(job: Job, message: str, status: str = "failed") -> dict[str, Any]:
    """The summary row of a block that failed (or, ``status`` ``"error"``, met an internal error)."""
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
        ctx.set_forkserver_preload(["postcal.batch.run", "postcal.fit.solve", "postcal.io.block"])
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
            row = failed_row(args[0], f"internal error: {type(exc).__name__}: {exc}", "error")
        try:
            conn.send((index, row))
        except OSError:  # the parent is gone
            return
        except Exception as exc:  # e.g. a row that does not pickle
            with contextlib.suppress(OSError):
                conn.send((index, failed_row(args[0], f"internal error: {type(exc).__name__}: "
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
    return failed_row(job, f"worker died ({how}) while solving this block")


def execute_local(todo: list[tuple[int, tuple[Any, ...]]], n_jobs: int, runner: Callable[..., dict[str, Any]],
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


def execute_dask(todo: list[tuple[int, tuple[Any, ...]]], scheduler: str, runner: Callable[..., dict[str, Any]],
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
                out[index] = failed_row(job, "worker died (Dask KilledWorker)" if died else
                                         f"internal error: {type(exc).__name__}: {exc}",
                                         "failed" if died else "error")
            done(len(out))
    finally:
        client.close()  # type: ignore[no-untyped-call]  # distributed: no annotations
    return out
