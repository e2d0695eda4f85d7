"""Every write checked (the output side): batch output folders that cannot leave
--out, two runs on one output, a cut pipe, stale and partial figures, figure names that do not
collide, and figure workers that always end."""

from __future__ import annotations

import fcntl
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from postcal.batch.jobs import discover, folder_name
from postcal.batch.run import run_one
from postcal.cli import main

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
STRIP = SAMPLES / "strip"
POSIX = pytest.mark.skipif(sys.platform == "win32", reason="POSIX pipes and signals")


def run(*args, input=None):
    return CliRunner().invoke(main, [str(a) for a in args], input=input)


def _postcal(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "from postcal.cli import main; main()",
                             *map(str, args)], **kw)


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


# --- batch: output folders inside --out ----------------------------------------------------------


@pytest.mark.parametrize("name, expect", [
    ("b00", "b00"), ("Strip 3 (north)", "Strip 3 (north)"), ("..", None), (".", None),
    ("", None), (".hidden", None), ("a\nb", None), ("x" * 101, None)])
def test_folder_name_is_one_plain_component(name, expect):
    got = folder_name(name)
    if expect is not None:
        assert got == expect
    else:
        assert re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9._-]*-[0-9a-f]{8}", got), got
        assert len(got) <= 69
    assert got not in (".", "..") and "/" not in got and not got.startswith(".")


def test_folder_names_of_different_names_differ():
    names = ["..", ".", "...", "a b", "a_b", "a/b", "a\tb", ".a b"]
    assert len({folder_name(n) for n in names}) == len(names)


def test_dot_named_block_files_write_inside_out_and_a_failure_keeps_the_parent(tmp_path):
    """``...csv`` has the stem ``..``: before, its outputs went to the parent of --out (replacing
    the user's corrected.csv there under --force) and, when that block later failed, the
    parent's corrected.csv and report.json were deleted; ``..csv`` wrote into --out itself."""
    blocks = tmp_path / "in"
    blocks.mkdir()
    shutil.copy(STRIP / "block.csv", blocks / "...csv")
    shutil.copy(STRIP / "block.csv", blocks / "..csv")
    work = tmp_path / "work"
    out = work / "out"
    out.mkdir(parents=True)
    for name in ("corrected.csv", "report.json", "job.json"):
        (work / name).write_text(f"the user's {name}\n")
    parent = _files(work)
    config = STRIP / "postcal.yaml"

    r = run("batch", blocks / "...csv", blocks / "..csv", "--out", out, "--config", config,
            "--jobs", 1, "--force")
    assert r.exit_code == 0, r.output
    assert {k: v for k, v in _files(work).items() if not k.startswith("out/")} == parent
    folders = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert folders == sorted([folder_name(".."), folder_name(".")]), folders
    assert not (out / "corrected.csv").exists() and not (out / "report.json").exists()
    for f in folders:
        assert (out / f / "corrected.csv").read_bytes().startswith(b"strip,model,point")
    assert f"outputs in {folder_name('..')}/" in (out / "summary.csv").read_text()

    (blocks / "...csv").write_text("strip,model\nS1,M1\n")  # now the block fails
    r = run("batch", blocks / "...csv", blocks / "..csv", "--out", out, "--config", config,
            "--jobs", 1, "--force")
    assert r.exit_code == 1, r.output
    assert {k: v for k, v in _files(work).items() if not k.startswith("out/")} == parent
    assert not (out / folder_name("..") / "corrected.csv").exists()
    assert (out / folder_name(".") / "corrected.csv").exists()


def test_a_failed_block_takes_its_old_figures_with_it(tmp_path):
    """batch --plots, then a rerun in which the block fails: before, corrected.csv, report.json
    and job.json went but figures/report.html of the old inputs stayed."""
    src = tmp_path / "in" / "b"
    src.mkdir(parents=True)
    (src / "block.csv").write_text("strip,model\nS1,M1\n")
    out = tmp_path / "out"
    old = out / "b"
    (old / "figures").mkdir(parents=True)
    for name in ("corrected.csv", "report.json", "job.json", "figures/report.html",
                 "figures/parameters.png"):
        (old / name).write_text("of the old inputs\n")
    (job,) = discover([src])
    row = run_one(job, str(out), None, plots=True)
    assert row["status"] == "failed"
    assert list(old.iterdir()) == []


# --- two runs, one output ----------------------------------------------------------------------


def test_a_file_that_appears_during_the_run_is_not_replaced(tmp_path, monkeypatch):
    """Two runs with the same -o and --report, without --force: both passed the "exists
    already" check and one silently replaced the other's outputs.  Here the other run's file
    appears between the check and the final step."""
    import postcal.io.writers

    real = postcal.io.writers.write_json
    other = tmp_path / "o.csv"

    def write_json_while_another_run_finishes(path, data):
        real(path, data)
        other.write_text("the other run's output\n")

    monkeypatch.setattr(postcal.io.writers, "write_json", write_json_while_another_run_finishes)
    r = run("solve", STRIP / "block.csv", "--config", STRIP / "postcal.yaml", "-o", other,
            "--report", tmp_path / "r.json")
    assert r.exit_code == 2, r.output
    assert "another process created this file" in r.output and "--force" in r.output
    assert other.read_text() == "the other run's output\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.csv"]  # no report, no temporaries

    r = run("solve", STRIP / "block.csv", "--config", STRIP / "postcal.yaml", "-o", other,
            "--report", tmp_path / "r.json", "--force")
    assert r.exit_code == 0, r.output
    assert other.read_bytes().startswith(b"strip,model,point") and (tmp_path / "r.json").exists()


@POSIX
def test_two_runs_started_together_on_one_output(tmp_path):
    """Two solves with the same -o and --report, no --force.
    Whatever the interleaving, one run writes both files and exits 0, the other exits 2 (at
    the check, or at the final step) and replaces nothing."""
    args = ["solve", STRIP / "block.csv", "--config", STRIP / "postcal.yaml", "-o",
            tmp_path / "o.csv", "--report", tmp_path / "r.json"]
    runs = [_postcal(*args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read().decode()) for p in runs]
    for p in runs:
        p.stderr.close()
    assert sorted(code for code, _ in results) == [0, 2], results
    loser = next(text for code, text in results if code == 2)
    assert "Traceback" not in loser and ("exists already" in loser or "another process" in loser)
    assert sorted(q.name for q in tmp_path.iterdir()) == ["o.csv", "r.json"]
    assert (tmp_path / "o.csv").read_bytes().startswith(b"strip,model,point")


def test_a_figure_that_appears_during_the_run_is_not_replaced(tmp_path, monkeypatch):
    """The staged figures move in like the files: the first conflict undoes every link made."""
    pytest.importorskip("matplotlib")
    from postcal.io.atomic import atomic_write
    from postcal.io.outputs import OutputPlan

    target = tmp_path / "plots"
    plan = OutputPlan([], force=False)
    with pytest.raises(Exception, match="another process created"):
        with plan:
            atomic_write(tmp_path / "c.csv", lambda h: h.write(b"c\n"))
            with plan.staged_dir(target) as stage:
                for name in ("a.png", "b.png", "c.png"):
                    (stage / name).write_bytes(name.encode())
            target.mkdir()
            (target / "b.png").write_bytes(b"the other run's\n")
    assert _files(tmp_path) == {"plots/b.png": b"the other run's\n"}
    assert [p.name for p in tmp_path.iterdir()] == ["plots"]


# --- a cut pipe ----------------------------------------------------------------------------------


def _small_pipe() -> tuple[int, int]:
    """A pipe that holds 4 KiB: a corrected block or a summary does not fit, as a 280 kB
    output does not fit into a default one."""
    r, w = os.pipe()
    fcntl.fcntl(w, getattr(fcntl, "F_SETPIPE_SZ", 1031), 4096)
    return r, w


@POSIX
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="F_SETPIPE_SZ")
@pytest.mark.parametrize("unbuffered", ["1", ""], ids=["PYTHONUNBUFFERED", "buffered"])
@pytest.mark.parametrize("extra", [("-o", "-"), ()], ids=["output", "summary"])
def test_a_pipe_cut_after_100_bytes_is_an_error(tmp_path, extra, unbuffered):
    """``postcal solve BLOCK -o - | head -c 100`` exited 0: with PYTHONUNBUFFERED standard
    output is a raw stream, whose short write (what the pipe took before its reader left) the
    writers did not check."""
    r, w = _small_pipe()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    if unbuffered:
        env["PYTHONUNBUFFERED"] = unbuffered
    block = SAMPLES / "block"  # corrected block 38 kB, summary 5.5 kB
    p = _postcal("solve", block / "block.csv", "--config", block / "postcal.yaml", *extra,
                 stdout=w, stderr=subprocess.PIPE, env=env)
    os.close(w)
    with os.fdopen(r, "rb", buffering=0) as reader:  # unbuffered: takes 100 bytes, no more
        head = b""
        while len(head) < 100:  # a pipe may return less than asked
            part = reader.read(100 - len(head))
            if not part:
                break
            head += part
        # then the reader goes, like head -c 100
    _, err = p.communicate(timeout=300)
    text = err.decode()
    assert len(head) == 100
    assert p.returncode == 1, text
    assert "Traceback" not in text and "closed the pipe" in text and "cut" in text


@POSIX
def test_summary_onto_a_full_device_is_an_error(tmp_path):
    with open("/dev/full", "wb") as full:
        p = _postcal("solve", STRIP / "block.csv", "--config", STRIP / "postcal.yaml",
                     stdout=full, stderr=subprocess.PIPE)
        _, err = p.communicate(timeout=300)
    text = err.decode()
    assert p.returncode == 1, text
    assert "Traceback" not in text and "standard output" in text and "no space left" in text


# --- partial figures ------------------------------------------------------------------------------


@POSIX
@pytest.mark.parametrize("command, signum", [("report", signal.SIGTERM), ("report", signal.SIGINT),
                                             ("solve", signal.SIGTERM)])
def test_an_interrupted_drawing_leaves_no_figure_folder(tmp_path, command, signum):
    """SIGTERM or SIGINT while ``postcal report`` or ``solve --plots`` draws: before, a new
    figure folder with part of its PNGs.  Now no folder, no other output, no temporary."""
    pytest.importorskip("matplotlib")
    block = SAMPLES / "block"
    r = run("solve", block / "block.csv", "--config", block / "postcal.yaml", "--report",
            tmp_path / "r.json")
    assert r.exit_code == 0, r.output
    out = tmp_path / "figs"
    if command == "report":
        args = ["report", tmp_path / "r.json", "--out", out, "--per-strip"]
    else:
        args = ["solve", block / "block.csv", "--config", block / "postcal.yaml", "-o",
                tmp_path / "c.csv", "--plots", out]
    p = _postcal(*args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 240
    while not (list(tmp_path.glob(".figs.*.tmp/*.png")) or list(out.glob("*.png"))):
        assert time.time() < deadline and p.poll() is None, "no figure was ever drawn"
        time.sleep(0.02)
    p.send_signal(signum)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 128 + signum, err.decode()
    assert sorted(q.name for q in tmp_path.iterdir()) == ["r.json"]  # no folder, no temporaries


# --- figure names -----------------------------------------------------------------------------------


def test_strip_file_names_are_unique_and_safe():
    from postcal.report.figures import strip_file_names

    ids = ["A/B", "A_B", "A B", "S1", "s1", "S2", "..", "é", "A_B-" + "0" * 8]
    names = strip_file_names(ids)
    assert names["A_B"] == "A_B" and names["S2"] == "S2"  # plain ids keep their names
    assert names["S1"] != "S1" and names["s1"] != "s1"  # one file on a case-insensitive disk
    assert len({v.lower() for v in names.values()}) == len(ids)
    assert all(re.fullmatch(r"[A-Za-z0-9_-]+", v) for v in names.values()), names
    assert strip_file_names(list(reversed(ids))) == names  # not the order of the strips


def test_strips_whose_ids_differ_in_punctuation_get_their_own_figures(tmp_path, monkeypatch):
    """Strip ids ``A/B``, ``A_B`` and ``A B`` shared histograms_strip_A_B.png, and report.html
    showed one picture under three captions.  (Small stand-in pictures, one colour per strip.)"""
    pytest.importorskip("matplotlib")
    import hashlib

    import postcal.report.figures as figures

    text = (SAMPLES / "block" / "block.csv").read_text()
    header, *rows = text.splitlines()
    assert header.startswith("strip,")
    rename = {"S1": "A/B", "S2": "A_B", "S3": "A B"}
    rows = [rename.get(r.split(",", 1)[0], r.split(",", 1)[0]) + "," + r.split(",", 1)[1]
            for r in rows]
    (tmp_path / "block.csv").write_text("\n".join([header, *rows]) + "\n")
    r = run("solve", tmp_path / "block.csv", "--config", SAMPLES / "block" / "postcal.yaml",
            "--report", tmp_path / "r.json")
    assert r.exit_code == 0, r.output
    plt = figures.require_matplotlib()

    def picture(report, *args):
        key = hashlib.sha256(repr(args).encode()).digest()
        fig = plt.figure(figsize=(0.3, 0.3), dpi=10, facecolor=tuple(b / 255 for b in key[:3]))
        return fig, {}

    for name in ("histograms", "vectors", "deformation", "parameters", "correlations",
                 "check_points"):
        monkeypatch.setattr(figures, name, picture)
    r = run("report", tmp_path / "r.json", "--out", tmp_path / "f", "--per-strip")
    assert r.exit_code == 0, r.output
    made = sorted(p.name for p in (tmp_path / "f").glob("histograms_strip_*.png"))
    assert len(made) == 4, made
    page = (tmp_path / "f" / "report.html").read_text()
    pictures = {}
    for img, caption in re.findall(r'<img alt="[^"]*" src="data:image/png;base64,([^"]+)">'
                                   r"<figcaption>Junction discrepancies, strip ([^<]+)</figcaption>",
                                   page):
        pictures[caption] = img
    assert set(pictures) == {"A/B", "A_B", "A B", "S4"}
    assert len(set(pictures.values())) == 4  # four different pictures


# --- the figure workers always end ---------------------------------------------------------------

MANY_REPORTS = """
import os, sys
os.cpu_count = lambda: 2  # two workers whatever the machine
import postcal.report.figures as figures
import postcal.report.pool as pool
from postcal.io.outputs import OutputPlan
plt = figures.require_matplotlib()
def tiny(k):
    return lambda: (plt.figure(figsize=(0.3, 0.3), dpi=10), {"k": k})
def numbers_only(i):  # the pool's work without the drawing: many rounds in little time
    return {"k": i, "pid": os.getpid()}
n, folder = int(sys.argv[1]), sys.argv[2]
with OutputPlan():  # its SIGTERM handler is what the workers inherit in postcal report
    for it in range(n):
        if it % 20 == 0:  # small figures now and then, as a report draws them
            pool._JOBS = [(os.path.join(folder, f"f{k}.png"), tiny(k))
                          for k in range(pool.PARALLEL_FROM)]
            got = list(pool._map_jobs(pool.PARALLEL_FROM))
            pool._JOBS = []
        else:
            draw, pool._draw = pool._draw, numbers_only
            got = list(pool._map_jobs(pool.PARALLEL_FROM))
            assert {g["pid"] for g in got} - {os.getpid()}, "drawn here, not by the workers"
            pool._draw = draw
        assert [g["k"] for g in got] == list(range(pool.PARALLEL_FROM)), got
print("rounds", n)
"""


@POSIX
def test_the_figure_workers_always_end(tmp_path):
    """``postcal report`` hung about 3 runs in 150 at the end of the fork pool: the pool ended
    its workers with SIGTERM, whose inherited Python handler never ran in a worker that was
    just going back to wait for a task.  200 rounds of the workers (every 20th with small
    figures); a hang fails the test by its timeout."""
    pytest.importorskip("matplotlib")
    p = subprocess.run([sys.executable, "-c", MANY_REPORTS, "200", str(tmp_path)],
                       capture_output=True, timeout=600)
    assert p.returncode == 0, p.stderr.decode()
    assert p.stdout.decode().split() == ["rounds", "200"]
    assert len(list(tmp_path.glob("f*.png"))) == 8 and not list(tmp_path.glob(".*"))


def test_one_atomic_writer():
    import postcal.batch.run
    import postcal.io.atomic
    import postcal.io.writers

    assert postcal.io.writers.atomic_write is postcal.io.atomic.atomic_write
    assert not hasattr(postcal.batch.run, "_replace_atomically")
    assert not hasattr(postcal.batch.run, "_replace_folder")


def test_a_table_and_its_dataframe_write_the_same_csv(tmp_path):
    """write_csv of a pyarrow Table (the direct method's corrected table) and of the same
    table as a pandas DataFrame (the other outputs): the same bytes, the floats rounded slice
    by slice to 14 digits of their column's largest value, NaN an empty cell, text unquoted."""
    import numpy as np
    import pandas as pd
    import pyarrow as pa

    from postcal.io.writers import write_csv

    rng = np.random.default_rng(1)
    n = 250_000  # three slices of rows
    frame = pd.DataFrame({"point": [f"P{i}" for i in range(n)],
                          "x": 5e6 + rng.normal(0, 100, n), "dx": rng.normal(0, 1e-3, n),
                          "v": np.where(np.arange(n) % 7 == 0, np.nan, 1.4e-17),
                          "none": np.full(n, np.nan), "k": np.arange(n)})
    write_csv(tmp_path / "frame.csv", frame)
    write_csv(tmp_path / "arrow.csv", pa.Table.from_pandas(frame, preserve_index=False))
    a, b = (tmp_path / "frame.csv").read_bytes(), (tmp_path / "arrow.csv").read_bytes()
    assert a == b
    lines = a.decode().splitlines()
    assert lines[0] == "point,x,dx,v,none,k"
    assert lines[1].split(",")[3:5] == ["", ""]  # NaN: empty
    back = pd.read_csv(tmp_path / "arrow.csv")
    np.testing.assert_allclose(back["x"], frame["x"], rtol=0, atol=1e-7)
