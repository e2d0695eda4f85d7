"""Determinism (docs/validation.md, "BLAS threads"): reruns write the same bytes, 1 and 2 BLAS
threads agree to stated tolerances, separate processes and forked figure workers write the
same files."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from postcal.cli import main

from ..house.test_imports import equal_numbers
from ..io.test_outputs import CONTROL, SAMPLES, postcal_process
from ..report.test_figures import run


@pytest.fixture
def work(tmp_path):
    """samples/strip with a control file, in a folder of its own."""
    for name in ("block.csv", "postcal.yaml"):
        shutil.copy(SAMPLES / "strip" / name, tmp_path / name)
    (tmp_path / "control.csv").write_text(CONTROL)
    return tmp_path


@pytest.fixture
def direct(tmp_path):
    """samples/block solved by the direct method, with its report and figures."""
    r = run("solve", SAMPLES / "block" / "block.csv", "--method", "direct", "--config",
            SAMPLES / "block" / "postcal.yaml", "--report", tmp_path / "report.json", "--plots",
            tmp_path / "plots")
    assert r.exit_code == 0, r.output
    return tmp_path


def _rigorous_runs(tmp_path, threads):
    """Simulate 450 models (50 strips of 9) and solve them once per entry of ``threads``;
    the bytes of -o, --points and --report of each run."""
    from pathlib import Path

    from click.testing import CliRunner

    sample = Path(__file__).resolve().parents[2] / "samples" / "photo" / "sim.yaml"
    sim = tmp_path / "sim.yaml"
    sim.write_text(sample.read_text().replace("strips: 4", "strips: 50").replace("photos: 16", "photos: 10"))
    r = CliRunner().invoke(main, ["-q", "simulate", "--config", str(sim), "--out", str(tmp_path / "sim")])
    assert r.exit_code == 0, r.output
    s = tmp_path / "sim"
    written = []
    for k, n in enumerate(threads):
        names = (f"o{k}.csv", f"p{k}.csv", f"r{k}.json")
        r = CliRunner().invoke(main, ["-q", "--threads", n, "solve", str(s / "block.csv"), "--config",
                                      str(s / "postcal.yaml"), "--control", str(s / "control.csv"),
                                      "-o", str(tmp_path / names[0]), "--points",
                                      str(tmp_path / names[1]), "--report", str(tmp_path / names[2])])
        assert r.exit_code == 0, r.output
        written.append([(tmp_path / name).read_bytes() for name in names])
    return written


def test_reruns_are_byte_identical_and_thread_counts_agree(tmp_path):
    """The determinism promise (docs/validation.md, BLAS threads): the same settings write the
    same bytes.  1 and 2 BLAS threads (a blocked kernel may sum in another order) write the same
    coordinates and corrections to 1e-9 relative or 1e-10 m (measured: 6e-12 m on a 3 mm
    correction, 3e-13 relative on a coordinate), and the same report.json numbers to 1e-6
    relative (measured: 3.2e-8 at most, on the iterated statistics); a value on a rounding
    boundary of the written digits may flip its last digit.  Nothing more."""
    first, again, two = _rigorous_runs(tmp_path, ("1", "1", "2"))
    for a, b, what in zip(first, again, ("-o", "--points", "--report")):
        assert a == b, f"{what}: a rerun with the same settings wrote other bytes"
    for a, b, what, rel, floor in zip(first, two, ("-o", "--points", "--report"), (1e-9, 1e-9, 1e-6),
                                      (1e-10, 1e-10, 0.0)):
        bad = equal_numbers(a, b, rel, floor)
        assert not bad, f"{what}: {len(bad)} numbers differ by more than {rel:g} relative: {bad[:5]}"


def test_byte_identical_outputs_and_figures_across_processes(work):
    """Two separate runs (different hash seeds, figures drawn by forked workers): -o, --report
    (with the figures' data), --points and every file of --plots byte for byte the same."""
    pytest.importorskip("matplotlib")
    for k in (1, 2):
        out = work / f"run{k}"
        out.mkdir()
        p = postcal_process("solve", work / "block.csv", "--config", work / "postcal.yaml", "--method",
                     "rigorous", "--control", work / "control.csv", "-o", out / "c.csv",
                     "--report", out / "r.json", "--points", out / "p.csv", "--plots",
                     out / "plots", stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                     env={**os.environ, "PYTHONHASHSEED": str(k * 1000 + 7)})
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err.decode()
    one, two = ({q.relative_to(work / f"run{k}").as_posix(): q.read_bytes()
                 for q in sorted((work / f"run{k}").rglob("*")) if q.is_file()} for k in (1, 2))
    assert {"c.csv", "r.json", "p.csv", "plots/report.html", "plots/parameters.png"} <= set(one)
    assert b'"figures"' in one["r.json"]
    assert one.keys() == two.keys()
    assert [n for n in one if one[n] != two[n]] == []


PARALLEL = """
import json, os, sys
from pathlib import Path
import postcal.report.figures as F
import postcal.report.pool as pool
os.cpu_count = lambda: 2  # two workers whatever the machine
forked = []
real = pool._forked
pool._forked = lambda n, w: forked.append(n) or real(n, w)
report = json.loads(Path(sys.argv[1]).read_text())
out = Path(sys.argv[2])
pool.PARALLEL_FROM = 10_000
serial = F.render(report, out / "a", per_strip=True)
pool.PARALLEL_FROM = 1
parallel = F.render(report, out / "b", per_strip=True)
assert forked, "the figures were not drawn by forked workers"
assert [f.name for f in serial] == [f.name for f in parallel]
assert [f.data for f in serial] == [f.data for f in parallel]
for f in serial:
    assert (out / "a" / f.name).read_bytes() == (out / "b" / f.name).read_bytes(), f.name
print("same", len(serial))
"""


def test_parallel_drawing_gives_the_same_pngs(direct, tmp_path):
    """The figures drawn by two forked workers are those drawn in the process, byte for byte.
    In a process of its own: the pool forks only a process with one thread, and pytest's may
    have more (the drawing would then stay serial and the test compare serial with serial)."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    p = subprocess.run([sys.executable, "-c", PARALLEL, str(direct / "report.json"), str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split()[0] == "same" and int(p.stdout.split()[1]) > 1, p.stdout
