"""The output plan: no output destroys an input or another output, every
output is checked before any work, writes are atomic and leave no temporaries, special targets
(stdout, FIFO, device) are written into, a cut pipe is an error."""

from __future__ import annotations

import os
import shutil
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from postcal.cli import main

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
CONTROL = "point,x,y,z,sx,sy,sz\nT000_-01,0.58,-900.05,-0.03,0.05,0.05,0.05\n" \
          "T000_+01,0.32,899.76,0.36,0.05,0.05,0.05\nT009_+00,8281.7,-0.2,0.3,0.05,0.05,0.05\n"


@pytest.fixture
def work(tmp_path: Path) -> Path:
    for name in ("block.csv", "postcal.yaml"):
        shutil.copy(SAMPLES / "strip" / name, tmp_path / name)
    (tmp_path / "control.csv").write_text(CONTROL)
    return tmp_path


def run(*args, input=None):
    return CliRunner().invoke(main, [str(a) for a in args], input=input)


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def refused(r, *words: str) -> None:
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert r.exit_code == 2, r.output
    for w in words:
        assert w in r.output, r.output


def solve(work: Path, *extra):
    return run("solve", work / "block.csv", "--config", work / "postcal.yaml", *extra)


def rigorous(work: Path, *extra):
    return solve(work, "--method", "rigorous", "--control", work / "control.csv", *extra)


# --- nothing lost ------------------------------------------------------------------------------


@pytest.mark.parametrize("option", ["-o", "--report", "--points"])
def test_no_output_replaces_the_control_file(work, option):
    before = snapshot(work)
    refused(rigorous(work, option, work / "control.csv", "--force"), "control file", option)
    assert snapshot(work) == before


def test_adjust_never_replaces_the_configuration(work):
    before = snapshot(work)
    refused(run("adjust", work / "block.csv", "--config", work / "postcal.yaml", "--points",
                work / "postcal.yaml", "--force"), "configuration")
    refused(run("adjust", work / "block.csv", "--control", work / "control.csv", "--report",
                work / "control.csv", "--force"), "control file")
    assert snapshot(work) == before


def test_hard_link_and_symlink_to_an_input(work):
    os.link(work / "block.csv", work / "hard.csv")
    os.symlink(work / "postcal.yaml", work / "soft.yaml")
    before = snapshot(work)
    refused(solve(work, "-o", work / "hard.csv", "--force"), "block file")
    refused(solve(work, "--report", work / "soft.yaml", "--force"), "configuration")
    assert snapshot(work) == before


def test_two_outputs_one_file_in_different_spellings(work):
    refused(solve(work, "-o", work / "y.csv", "--report", f"{work}/./y.csv"), "same file")
    refused(run("adjust", work / "block.csv", "-o", work / "s.csv", "--points",
                f"{work}/../{work.name}/s.csv"), "same file")
    assert not (work / "y.csv").exists() and not (work / "s.csv").exists()


def test_an_unwritable_report_folder_fails_before_anything_is_written(work):
    # /proc refuses new files even to root (a chmod'ed folder does not stop root)
    r = solve(work, "-o", work / "o.csv", "--report", "/proc/postcal-report.json")
    refused(r, "--report", "cannot write")
    assert not (work / "o.csv").exists()


def test_a_missing_folder_is_refused_for_every_output(work):
    refused(solve(work, "-o", work / "o.csv", "--plots", work / "no" / "plots"), "does not exist")
    assert not (work / "no").exists() and not (work / "o.csv").exists()


def test_plots_do_not_replace_figures_without_force(work):
    pytest.importorskip("matplotlib")
    plots = work / "plots"
    plots.mkdir()
    (plots / "report.html").write_text("keep me")
    refused(solve(work, "-o", work / "o.csv", "--plots", plots), "report.html", "--force")
    assert (plots / "report.html").read_text() == "keep me" and not (work / "o.csv").exists()


def test_a_failed_run_leaves_no_output_and_no_temporary(work):
    before = snapshot(work)
    r = solve(work, "-o", work / "o.csv", "--report", work / "r.json", "--params", "pb2")
    assert r.exit_code == 1 and "estimable" in r.output
    assert snapshot(work) == before and not list(work.glob(".*"))


def test_a_failing_later_write_takes_the_earlier_outputs_with_it(work, monkeypatch):
    import postcal.io.writers

    def broken(path, data):
        raise ValueError("Out of range float values are not JSON compliant")

    monkeypatch.setattr(postcal.io.writers, "write_json", broken)
    r = solve(work, "-o", work / "o.csv", "--report", work / "r.json")
    assert r.exit_code != 0 and postcal.io.writers  # the error itself is another test's business
    assert not (work / "o.csv").exists() and not list(work.glob(".*"))


def test_same_inputs_give_byte_identical_outputs(work):
    for k in (1, 2):
        assert rigorous(work, "-o", work / f"c{k}.csv", "--report", work / f"r{k}.json",
                        "--points", work / f"p{k}.csv").exit_code == 0
    for name in ("c", "r", "p"):
        ext = "json" if name == "r" else "csv"
        assert (work / f"{name}1.{ext}").read_bytes() == (work / f"{name}2.{ext}").read_bytes()


# --- special targets ---------------------------------------------------------------------------


def test_fifo_is_written_into_not_replaced(work):
    fifo = work / "out.fifo"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    r = solve(work, "-o", fifo, "--force")
    reader.join(timeout=30)
    assert r.exit_code == 0, r.output
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert got and got[0].startswith(b"strip,model,point")


def test_character_device_is_written_into_not_replaced(work):
    dev = Path("/dev/null")
    if os.geteuid() == 0:  # root could replace /dev/null itself: use a private null device
        dev = work / "null"
        os.mknod(dev, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
    r = solve(work, "-o", dev, "--force")
    assert r.exit_code == 0, r.output
    assert stat.S_ISCHR(os.stat(dev).st_mode)
    assert not list(dev.parent.glob(".null.*")) if dev.parent == work else True


def postcal_process(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "from postcal.cli import main; main()",
                             *map(str, args)], **kw)


@pytest.mark.parametrize("extra", [("-o", "-"), ()], ids=["output", "summary"])
def test_closed_stdout_is_an_error_exit(work, extra):
    err = work / "stderr.txt"
    with open(err, "wb") as e:
        p = postcal_process("solve", work / "block.csv", "--config", work / "postcal.yaml", *extra,
                     stdout=subprocess.PIPE, stderr=e)
        p.stdout.close()  # the reader is gone before the first byte: like `| head -0`
        code = p.wait(timeout=120)
    text = err.read_text()
    assert code == 1, text
    assert "Traceback" not in text and "pipe" in text
    assert len([line for line in text.splitlines() if line.startswith("postcal:") and
                "pipe" in line]) == 1


# --- signals ---------------------------------------------------------------------------------

SLOW_WRITER = """
import sys, time
from postcal.io.atomic import atomic_write
def slow(handle):
    for _ in range(2000):
        handle.write(b"x" * 100_000)
        handle.flush()
        time.sleep(0.005)
atomic_write(sys.argv[1], slow)
"""


def _start_slow_write(target: Path) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", SLOW_WRITER, str(target)])
    deadline = time.time() + 60
    while not list(target.parent.glob(f".{target.name}.*.tmp")):
        assert time.time() < deadline and p.poll() is None, "the writer never started"
        time.sleep(0.05)
    time.sleep(0.3)  # well inside the write
    return p


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_during_a_write_removes_the_temporary(tmp_path, signum):
    target = tmp_path / "big.csv"
    target.write_text("old\n")
    p = _start_slow_write(target)
    p.send_signal(signum)
    assert p.wait(timeout=30) == 128 + signum
    assert target.read_text() == "old\n"
    assert not list(tmp_path.glob(".*"))


def test_sigkill_during_a_large_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "big.csv"
    target.write_text("old\n")
    p = _start_slow_write(target)
    p.kill()
    p.wait(timeout=30)
    assert target.read_text() == "old\n"  # never partial
    stale = list(tmp_path.glob(".big.csv.*.tmp"))
    assert stale  # SIGKILL cannot be caught ...
    from postcal.io.atomic import atomic_write

    atomic_write(target, lambda h: h.write(b"new\n"))  # ... the next write removes it
    assert target.read_text() == "new\n" and not list(tmp_path.glob(".*"))
    # and absent stays absent
    fresh = tmp_path / "fresh.csv"
    p = _start_slow_write(fresh)
    p.kill()
    p.wait(timeout=30)
    assert not fresh.exists()


def test_an_output_among_the_files_of_a_folder_output(work):
    (work / "plots").mkdir()
    refused(solve(work, "--report", work / "plots" / "report.html", "--plots", work / "plots"),
            "writes too")


def test_an_output_through_a_symlink_keeps_the_link(work):
    (work / "real.csv").write_text("old\n")
    os.symlink(work / "real.csv", work / "link.csv")
    assert solve(work, "-o", work / "link.csv", "--force").exit_code == 0
    assert (work / "link.csv").is_symlink()
    assert (work / "real.csv").read_text().startswith("strip,model,point")


SLOW_SOLVE = """
import sys, time
def slow_write(path, table):  # a large -o: writing takes a while
    from postcal.io.atomic import atomic_write
    def write(handle):
        for _ in range(3000):
            handle.write(b"1,2,3\\n" * 20_000)
            time.sleep(0.005)
    atomic_write(path, write)
import postcal.io.writers as writers
writers.write_csv = slow_write
from postcal.cli import main
main(sys.argv[1:])
"""


def test_sigkill_during_the_write_of_a_large_output_of_solve(work):
    target = work / "corrected.csv"
    target.write_text("old\n")
    p = subprocess.Popen([sys.executable, "-c", SLOW_SOLVE, "solve", str(work / "block.csv"),
                          "--method", "direct", "--config", str(work / "postcal.yaml"), "-o",
                          str(target), "--force"], stdout=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not list(work.glob(".corrected.csv.*.tmp")):
        assert time.time() < deadline and p.poll() is None, "the write never started"
        time.sleep(0.05)
    time.sleep(0.5)
    p.kill()
    p.wait(timeout=30)
    assert target.read_text() == "old\n"


def test_a_forked_child_ended_by_sigterm_keeps_the_parents_temporaries(tmp_path):
    """The figures of --plots are drawn by forked workers, and the pool ends them with SIGTERM.
    A worker's signal handler must not remove the outputs its parent has staged: before the
    fix ``solve -o c.csv --report r.json --plots f`` lost them now and then and exited 1 with
    a FileNotFoundError traceback from the final rename."""
    from postcal.io.atomic import atomic_write
    from postcal.io.outputs import OutputPlan

    with OutputPlan():
        atomic_write(tmp_path / "a.csv", lambda h: h.write(b"data\n"))
        pid = os.fork()
        if pid == 0:  # the child: what Pool.terminate does to an idle worker
            os.kill(os.getpid(), signal.SIGTERM)
            os._exit(0)
        _, status = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(status) == 128 + signal.SIGTERM  # its handler ran
        assert len(list(tmp_path.glob(".a.csv.*.tmp"))) == 1
    assert (tmp_path / "a.csv").read_bytes() == b"data\n"
    assert not list(tmp_path.glob(".*"))


