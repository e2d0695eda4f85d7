"""postcal batch under faults: dying workers, a killed parent, interrupted writes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

from postcal.batch.jobs import discover
from postcal.batch.run import run_batch, run_one
from postcal.cli import main

from .test_batch import small_blocks

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")


@dataclass(frozen=True)
class Faulty:
    """A runner (what a worker calls for a block) that misbehaves for some blocks.

    ``exit``: os._exit; ``kill``: SIGKILL of its own process; ``hang``: writes its pid to
    ``marker`` and sleeps.
    """

    exit: frozenset = field(default_factory=frozenset)
    kill: frozenset = field(default_factory=frozenset)
    hang: frozenset = field(default_factory=frozenset)
    marker: str = ""

    def __call__(self, job, *args, **kwargs) -> dict:
        if job.name in self.exit:
            os._exit(3)
        if job.name in self.kill:
            os.kill(os.getpid(), signal.SIGKILL)
        if job.name in self.hang:
            Path(self.marker).write_text(str(os.getpid()))
            time.sleep(600)
        return run_one(job, *args, **kwargs)


def _children(pid: int) -> set[int]:
    """The child processes of ``pid`` (Linux /proc; empty elsewhere)."""
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out |= {int(c) for c in (task / "children").read_text().split()}
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


def test_a_dying_worker_is_its_blocks_failure_and_the_batch_goes_on(tmp_path):
    paths = small_blocks(tmp_path / "in", 6)
    jobs = discover(paths)
    faulty = Faulty(exit=frozenset({"b01"}), kill=frozenset({"b03"}))
    for n in (1, 2):
        table = run_batch(jobs, str(tmp_path / f"o{n}"), str(tmp_path / "in" / "common.yaml"),
                          n_jobs=n, runner=faulty)
        assert list(table["block"]) == [p.name for p in paths]
        assert list(table["status"]) == ["ok", "failed", "ok", "failed", "ok", "ok"]
        assert table.loc[1, "message"].startswith("worker died (exit status 3)")
        assert table.loc[3, "message"].startswith("worker died (killed by signal SIGKILL)")


def test_worker_death_through_the_cli_exit_1(tmp_path, monkeypatch):
    paths = small_blocks(tmp_path / "in", 3)
    monkeypatch.setattr("postcal.batch.run.RUNNER", Faulty(kill=frozenset({"b00"})))
    r = CliRunner().invoke(main, ["batch", *map(str, paths), "--out", str(tmp_path / "o"),
                                  "--config", str(tmp_path / "in" / "common.yaml"), "--jobs", "2",
                                  "--method", "direct"])
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert "b00: worker died (killed by signal SIGKILL)" in r.output
    assert "2 ok, 1 failed" in r.output


PARENT = """
import sys
sys.path.insert(0, {root!r})
import postcal.batch.run
from tests.cli.test_batch_faults import Faulty
postcal.batch.run.RUNNER = Faulty(kill=frozenset({{"b05"}}), hang=frozenset({{"b15"}}), marker={marker!r})
from postcal.cli import main
main(sys.argv[1:], prog_name="postcal")
"""


def test_killed_worker_then_killed_parent_then_resume(tmp_path):
    """24 blocks: one worker killed (b05), then the parent killed while b15 runs (its worker must
    die with it); --resume completes with the summary of an undisturbed run."""
    paths = small_blocks(tmp_path / "in", 24)
    common = str(tmp_path / "in" / "common.yaml")
    out, marker = tmp_path / "out", tmp_path / "hanging.pid"
    # the direct method: this test is about faults, and it must run well within its deadlines
    # on a loaded machine
    args = ["batch", *map(str, paths), "--out", str(out), "--config", common, "--jobs", "2",
            "--method", "direct", "-q"]
    script = PARENT.format(root=str(ROOT), marker=str(marker))
    parent = subprocess.Popen([sys.executable, "-c", script, *args], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE)
    deadline = time.monotonic() + 180  # generous: CI machines are shared
    while not marker.exists() or not marker.read_text():
        assert parent.poll() is None, parent.stderr.read().decode()
        assert time.monotonic() < deadline, "b15 never started"
        time.sleep(0.05)
    worker = int(marker.read_text())
    workers = _children(parent.pid) | {worker}
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    parent.stderr.close()
    deadline = time.monotonic() + 30
    # the parent's death takes its workers with it; wait for all of them before looking at
    # what finished (a worker may complete the block it is on while it notices)
    while alive := [w for w in workers if _alive(w)]:
        assert time.monotonic() < deadline, f"worker(s) {alive} outlived the parent"
        time.sleep(0.05)
    assert not (out / "summary.csv").exists()
    finished = {p.parent.name for p in out.glob("*/job.json")}
    assert "b05" not in finished and "b15" not in finished and finished
    for name in ("corrected.csv", "report.json"):  # no half-written output under its name
        for path in out.glob(f"*/{name}"):
            assert path.read_bytes().endswith(b"\n"), path

    r = CliRunner().invoke(main, [*args[:-1], "--resume"])
    assert r.exit_code == 0, r.output
    table = pd.read_csv(out / "summary.csv")
    assert list(table["block"]) == [p.name for p in paths]
    assert set(table.loc[table["block"].isin(finished), "status"]) == {"skipped"}
    assert set(table.loc[~table["block"].isin(finished), "status"]) == {"ok"}
    assert f"{len(finished)} skipped (up to date)" in r.output
    assert not list(out.glob("*/.*"))  # what the killed run was writing is cleaned up

    reference = run_batch(discover(paths), str(tmp_path / "ref"), common, "direct", n_jobs=2)
    values = [c for c in table.columns if c not in ("status", "message", "seconds")]
    pd.testing.assert_frame_equal(table[values], _reread(reference)[values], check_dtype=False)
    for p in paths:
        assert (out / p.name / "report.json").read_bytes() == \
            (tmp_path / "ref" / p.name / "report.json").read_bytes()


def _reread(table: pd.DataFrame) -> pd.DataFrame:
    """A summary table as read back from summary.csv."""
    import io

    return pd.read_csv(io.StringIO(table.to_csv(index=False)))


def test_interrupted_write_leaves_the_old_file(tmp_path):
    target = tmp_path / "report.json"
    target.write_text("old")

    def half(handle) -> None:
        handle.write(b"new, but not fin")
        raise KeyboardInterrupt

    from postcal.io.atomic import atomic_write  # the one writer, also of postcal batch

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, half)
    assert target.read_text() == "old" and list(tmp_path.iterdir()) == [target]


def test_a_block_killed_while_writing_is_not_up_to_date(tmp_path, monkeypatch):
    """The worker dies after corrected.csv and before report.json: --resume reruns it."""
    paths = small_blocks(tmp_path / "in", 2)
    common = str(tmp_path / "in" / "common.yaml")
    jobs = discover(paths)
    first = run_batch(jobs, str(tmp_path / "o"), common, n_jobs=1)
    assert set(first["status"]) == {"ok"}
    (paths[0] / "postcal.yaml").write_text("estimation:\n  pairs: all\n")  # b00 must rerun
    jobs = discover(paths)
    table = run_batch(jobs, str(tmp_path / "o"), common, n_jobs=1, resume=True,
                      runner=die_after_corrected)
    assert list(table["status"]) == ["failed", "skipped"]
    assert not (tmp_path / "o" / "b00" / "job.json").exists()
    table = run_batch(jobs, str(tmp_path / "o"), common, n_jobs=1, resume=True)
    assert list(table["status"]) == ["ok", "skipped"]


def die_after_corrected(job, *args, **kwargs) -> dict:
    """A runner whose worker dies between writing corrected.csv and report.json."""
    import postcal.io.writers

    real = postcal.io.writers.write_json

    def dying(*a, **k):
        os._exit(9)

    postcal.io.writers.write_json = dying
    try:
        return run_one(job, *args, **kwargs)
    finally:
        postcal.io.writers.write_json = real


@dataclass(frozen=True)
class SlowWrite:
    """A runner whose block ``slow`` writes a large corrected.csv slowly (about 30 s)."""

    slow: str

    def __call__(self, job, *args, **kwargs) -> dict:
        if job.name != self.slow:
            return run_one(job, *args, **kwargs)
        import postcal.io.writers
        from postcal.io.atomic import atomic_write

        real = postcal.io.writers.write_csv

        def slow(path, table):
            def write(handle):
                handle.write(table.to_pandas().to_csv(index=False).encode())
                for _ in range(3000):
                    handle.write(b"0,0,0\n" * 200)
                    handle.flush()
                    time.sleep(0.01)

            atomic_write(path, write)  # the temporary of the one writer grows slowly

        postcal.io.writers.write_csv = slow
        try:
            return run_one(job, *args, **kwargs)
        finally:
            postcal.io.writers.write_csv = real


SLOW_PARENT = """
import sys
sys.path.insert(0, {root!r})
import postcal.batch.run
from tests.cli.test_batch_faults import SlowWrite
postcal.batch.run.RUNNER = SlowWrite({slow!r})
from postcal.cli import main
main(sys.argv[1:], prog_name="postcal")
"""


def test_sigkill_of_a_batch_during_a_large_write_then_resume(tmp_path):
    """b01 changed since the last run; the batch and its worker are killed (SIGKILL) while
    b01's new corrected.csv is half written: the old file stays, whole; --resume reruns b01
    only, cleans up the temporary and gives the outputs of an undisturbed run."""
    paths = small_blocks(tmp_path / "in", 4)
    common = str(tmp_path / "in" / "common.yaml")
    out = tmp_path / "out"
    args = ["batch", *map(str, paths), "--out", str(out), "--config", common, "--jobs", "2",
            "--method", "direct", "-q"]
    assert CliRunner().invoke(main, args).exit_code == 0
    old = {p.name: (out / p.name / "corrected.csv").read_bytes() for p in paths}
    table = pd.read_csv(paths[1] / "block.csv")
    table.loc[3, "x"] += 0.05
    table.to_csv(paths[1] / "block.csv", index=False)
    parent = subprocess.Popen([sys.executable, "-c", SLOW_PARENT.format(root=str(ROOT), slow="b01"),
                               *args, "--resume"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 180
    while not (tmps := list((out / "b01").glob(".corrected.csv.*-*.tmp"))) or \
            tmps[0].stat().st_size < 100_000:  # well inside the write
        assert parent.poll() is None, parent.stderr.read().decode()
        assert time.monotonic() < deadline, "the write of b01 never started"
        time.sleep(0.05)
    worker = int(tmps[0].name[len(".corrected.csv."):].split("-")[0])
    parent.send_signal(signal.SIGKILL)
    os.kill(worker, signal.SIGKILL)
    parent.wait()
    parent.stderr.close()
    deadline = time.monotonic() + 30
    while _alive(worker):
        assert time.monotonic() < deadline, "the worker outlived its kill"
        time.sleep(0.05)
    assert (out / "b01" / "corrected.csv").read_bytes() == old["b01"]  # the old file, whole
    assert not (out / "b01" / "job.json").exists()  # ... and not taken as up to date
    r = CliRunner().invoke(main, [*args, "--resume"])
    assert r.exit_code == 0, r.output
    table = pd.read_csv(out / "summary.csv")
    assert dict(zip(table["block"], table["status"])) == {"b00": "skipped", "b01": "ok",
                                                          "b02": "skipped", "b03": "skipped"}
    assert not list(out.glob("*/.*"))
    run_batch(discover(paths), str(tmp_path / "ref"), common, "direct", n_jobs=1)
    for p in paths:
        for name in ("corrected.csv", "report.json"):
            assert (out / p.name / name).read_bytes() == (tmp_path / "ref" / p.name / name).read_bytes()
    assert (out / "b01" / "corrected.csv").read_bytes() != old["b01"]
