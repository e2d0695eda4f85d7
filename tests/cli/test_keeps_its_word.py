"""The command line keeps its word (issue 28, "The command line"): each bullet of the issue is
a test here, and each failed on f4d1806.

- the batch table prints the digits it has (sigma0 1.600 for 1.5966, RMS 522.0 for 522.4);
- ``postcal`` alone prints the usage (was: ``postcal: error: Usage: ...``, exit 2);
- the first missing thing named is the first one checked: the block file before the focal
  length;
- no reference to outputs that were not asked for (the corrected file without ``-o``);
- a block from ``postcal form`` solves without restating its camera (column
  ``focal_length_mm``);
- plurals (report.html: "1 tie pairs rejected");
- progress only on a terminal (``postcal report`` wrote its lines into a redirected stderr;
  ``postcal batch``: tests/cli/test_batch.py);
- ``-q`` with output files prints nothing but errors; the solver's internals only with ``-v``.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

from postcal.cli import main
from postcal.report.html import html_page

from ..formation.test_form import _files, _simulated, _spec

SAMPLES = Path(__file__).resolve().parents[2] / "samples"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def sample_block(tmp_path_factory):
    """samples/block solved: its report (the numbers the other outputs must show)."""
    tmp = tmp_path_factory.mktemp("sample")
    r = run("solve", SAMPLES / "block" / "block.csv", "--config", SAMPLES / "block" / "postcal.yaml",
            "--report", tmp / "r.json")
    assert r.exit_code == 0, r.output
    return json.loads((tmp / "r.json").read_text()), r.stdout


def test_the_batch_table_prints_the_digits_it_has(sample_block, tmp_path):
    report, _ = sample_block
    folder = tmp_path / "in" / "block"
    shutil.copytree(SAMPLES / "block", folder)
    r = run("batch", folder, "--out", tmp_path / "out", "--jobs", 1)
    assert r.exit_code == 0, r.output
    row = next(line for line in r.stdout.splitlines()[1:] if line.startswith("block "))
    cells = row.split()
    s0 = report["block"]["sigma0"]
    rms = 1000 * report["discrepancies"]["rms_before"]["z"]
    assert cells[4] == f"{s0:.3f}", (row, s0)  # status, models, pairs, sigma0
    assert cells[5] == f"{rms:.1f}", (row, rms)  # 522.4, not 522.0
    table = pd.read_csv(tmp_path / "out" / "summary.csv")
    assert table.loc[0, "sigma0"] == round(s0, 3)
    assert table.loc[0, "rms_z_before_mm"] == round(rms, 1)


def test_postcal_alone_prints_the_usage():
    r = run()
    assert r.exit_code == 0, r.output
    assert re.match(r"Usage: \S+ \[OPTIONS\] COMMAND", r.stdout), r.stdout[:80]
    assert "Commands:" in r.stdout and "solve" in r.stdout
    assert r.stderr == "" and "postcal: error" not in r.output


def test_a_missing_block_is_named_before_a_missing_setting(tmp_path):
    r = run("solve", tmp_path / "nofile.csv")
    assert r.exit_code == 2
    assert "nofile.csv: no such file" in r.stderr, r.stderr
    assert "focal length" not in r.stderr
    # also before a missing configuration file: the first input is named first
    r = run("solve", tmp_path / "nofile.csv", "--config", tmp_path / "nope.yaml")
    assert r.exit_code == 2
    assert "nofile.csv: no such file" in r.stderr and "nope.yaml" not in r.stderr, r.stderr


@pytest.fixture(scope="module")
def blundered(tmp_path_factory):
    """samples/strip with one model point 10 km off: its pair is rejected, its rows written
    uncorrected."""
    d = tmp_path_factory.mktemp("blunder")
    shutil.copy(SAMPLES / "strip" / "postcal.yaml", d / "postcal.yaml")
    t = pd.read_csv(SAMPLES / "strip" / "block.csv", dtype=str)
    t.loc[20, "x"] = repr(float(t.loc[20, "x"]) + 10_000.0)
    t.to_csv(d / "block.csv", index=False)
    return d


def test_no_reference_to_outputs_not_asked_for(blundered, tmp_path):
    args = ("solve", blundered / "block.csv", "--config", blundered / "postcal.yaml")
    r = run(*args)
    assert r.exit_code == 0, r.output
    line = next(x for x in r.stdout.splitlines() if "cannot be corrected" in x)
    assert "corrected file" not in r.stdout and "correction_flag" not in r.stdout, line
    out = tmp_path / "c.csv"
    r = run(*args, "-o", out)
    assert r.exit_code == 0, r.output
    assert f"{out} flags them in its column correction_flag" in " ".join(r.stdout.split())


def test_html_plurals(blundered, tmp_path):
    r = run("solve", blundered / "block.csv", "--config", blundered / "postcal.yaml",
            "--report", tmp_path / "r.json")
    assert r.exit_code == 0, r.output
    report = json.loads((tmp_path / "r.json").read_text())
    assert len(report["blunders"]) == 1
    page = html_page(report, [], tmp_path)
    assert "<p>1 tie pair rejected</p>" in page
    assert not re.search(r"\b1 (tie pairs|strips|models|points|rows|figures)\b", page)
    assert "(s)" not in page, page[page.index("(s)") - 80:page.index("(s)") + 10]


def test_a_formed_block_solves_without_restating_its_camera(tmp_path):
    spec = _spec(3.0, True)
    sim, lay, meas, _ = _simulated(spec)
    _files(tmp_path, spec, sim, lay, meas)
    r = run("form", tmp_path / "measurements.csv", "--camera", tmp_path / "camera.yaml",
            "--centres", tmp_path / "centres.csv", "-o", tmp_path / "block.csv")
    assert r.exit_code == 0, r.output
    block = pd.read_csv(tmp_path / "block.csv")
    assert (block["focal_length_mm"] == spec.flight.focal_length).all()
    r = run("solve", tmp_path / "block.csv", "--method", "direct")  # no --config, no -f
    assert r.exit_code == 0, r.output
    assert "[[Parameters]]" in r.stdout
    # the same camera constant given again is fine; another one is an error naming both
    assert run("solve", tmp_path / "block.csv", "--method", "direct", "--focal-length",
               spec.flight.focal_length).exit_code == 0
    r = run("solve", tmp_path / "block.csv", "--method", "direct", "--focal-length", 153)
    assert r.exit_code == 2
    assert "formed with the camera constant 152 mm" in r.stderr and "153 mm" in r.stderr
    assert "--focal-length" in r.stderr


def test_report_progress_only_on_a_terminal(sample_block, tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    report, _ = sample_block
    (tmp_path / "r.json").write_text(json.dumps(report))
    monkeypatch.setattr("postcal.cli.report.time.perf_counter", iter(range(0, 10_000, 5)).__next__)
    r = run("report", tmp_path / "r.json", "--out", tmp_path / "figs")
    assert r.exit_code == 0, r.output
    assert r.stderr == "", r.stderr  # a redirected stderr (a log file) gets no progress lines
    monkeypatch.setattr("postcal.cli.options.on_terminal", lambda: True)
    r = run("report", tmp_path / "r.json", "--out", tmp_path / "figs", "--force")
    assert r.exit_code == 0, r.output
    assert "postcal: report: figure" in r.stderr


def test_quiet_prints_nothing_but_errors(tmp_path):
    args = ("-q", "solve", SAMPLES / "block" / "block.csv", "--config",
            SAMPLES / "block" / "postcal.yaml")
    r = run(*args, "-o", tmp_path / "c.csv", "--report", tmp_path / "r.json")
    assert r.exit_code == 0, r.output
    assert r.stdout == "" and r.stderr == ""
    assert (tmp_path / "c.csv").is_file() and (tmp_path / "r.json").is_file()
    # the summary alone is the result: -q prints it (docs/cli.md)
    r = run(*args)
    assert r.exit_code == 0 and "[[Parameters]]" in r.stdout
    # the other commands with output files alike
    r = run("-q", "simulate", "--config", SAMPLES / "photo" / "sim.yaml", "--out", tmp_path / "sim")
    assert r.exit_code == 0 and r.output == "", r.output
    r = run("-q", "adjust", tmp_path / "sim" / "block.csv", "--control",
            tmp_path / "sim" / "control.csv", "--report", tmp_path / "a.json")
    assert r.exit_code == 0 and r.output == "", r.output
    # errors are still said
    r = run("-q", "solve", tmp_path / "nofile.csv", "-o", tmp_path / "x.csv")
    assert r.exit_code == 2 and "no such file" in r.stderr


def test_the_solver_internals_only_with_verbose(sample_block):
    _, text = sample_block
    assert "solver:" not in text and "factorisation" not in text and "LAPACK" not in text
    r = run("-v", "solve", SAMPLES / "block" / "block.csv", "--config",
            SAMPLES / "block" / "postcal.yaml")
    assert r.exit_code == 0, r.output
    assert "solver:" not in r.stdout
    assert re.search(r"postcal: info: solver: .*factorisations", r.stderr), r.stderr
