"""Figures and the HTML page of postcal report, drawn from the JSON report alone."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

from postcal.cli import main
from postcal.figures import png_size

SAMPLES = Path(__file__).resolve().parent.parent / "samples"
pytest.importorskip("matplotlib")


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def direct(tmp_path_factory):
    d = tmp_path_factory.mktemp("direct")
    r = run("solve", SAMPLES / "block" / "block.csv", "--method", "direct", "--config", SAMPLES / "block" / "postcal.yaml",
            "--report", d / "report.json", "--plots", d / "plots")
    assert r.exit_code == 0, r.output
    return d


def _triplets(block_csv: Path) -> int:
    """Tie triplets counted from the block file itself: consecutive models of a strip sharing
    the three tie points of the shared photo's column."""
    t = pd.read_csv(block_csv)
    n = 0
    for _, s in t.groupby("strip", sort=False):
        models = list(dict.fromkeys(s["model"]))
        pts = {m: set(s.loc[(s["model"] == m) & (s["kind"] != "pc"), "point"]) for m in models}
        n += sum(len(pts[a] & pts[b]) == 3 for a, b in zip(models, models[1:]))
    return n


EXPECTED = {"histograms_block.png": (900, 650), "vectors_before.png": (900, 700),
            "vectors_after.png": (900, 700), "deformation_block.png": (650, 800),
            "correlations.png": (650, 550)}


def test_every_figure_is_a_png_of_its_size(direct):
    plots = direct / "plots"
    for name, size in EXPECTED.items():
        assert png_size((plots / name).read_bytes()) == size, name
    from postcal.figures import parameters

    report = json.loads((direct / "report.json").read_text())
    n = len(parameters(report)[1]["parameters"])  # panels: three per row, 2.6 in each + title
    assert png_size((plots / "parameters.png").read_bytes()) == (1100, round(100 * (2.6 * -(-n // 3) + 0.8)))
    for s in ("S1", "S2", "S3", "S4"):
        assert png_size((plots / f"histograms_strip_{s}.png").read_bytes()) == (900, 650)
        assert (plots / f"deformation_strip_{s}.png").is_file()
    assert (plots / "report.html").is_file()


def test_histogram_counts_are_the_tie_triplets(direct):
    from postcal.figures import histograms

    report = json.loads((direct / "report.json").read_text())
    expected = _triplets(SAMPLES / "block" / "block.csv")
    assert expected == 40
    fig, data = histograms(report)
    for q, c in data["counts"].items():
        assert c["before"] == c["after"] == expected, q
    per_strip = sum(histograms(report, s)[1]["triplets"] for s in report["strips"])
    assert per_strip == expected


def test_vectors_draw_every_pair_and_report_rerenders(direct, tmp_path):
    report = json.loads((direct / "report.json").read_text())
    from postcal.figures import vectors

    _, data = vectors(report, "after")
    assert data["arrows"] == report["figures"]["pairs"]["total"] == report["block"]["tie_pairs"]
    r = run("report", direct / "report.json", "--out", tmp_path / "again")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "again" / "report.html").read_bytes() == (direct / "plots" / "report.html").read_bytes()


def test_rigorous_report_has_check_point_figure(tmp_path):
    sim = tmp_path / "sim"
    assert run("simulate", "--out", sim).exit_code == 0
    r = run("solve", sim / "block.csv", "--config", sim / "postcal.yaml", "--method", "rigorous",
            "--control", sim / "control.csv", "--plots", tmp_path / "plots")
    assert r.exit_code == 0, r.output
    for name in ("check_points.png", "control_points.png"):
        assert png_size((tmp_path / "plots" / name).read_bytes()) == (1000, 700), name


def test_without_matplotlib_a_clear_message_and_nothing_written(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    out = tmp_path / "corrected.csv"
    r = run("solve", SAMPLES / "block" / "block.csv", "--method", "direct", "--config", SAMPLES / "block" / "postcal.yaml",
            "-o", out, "--plots", tmp_path / "plots")
    assert r.exit_code == 2 and "pip install 'postcal[plot]'" in r.output
    assert not out.exists() and not (tmp_path / "plots").exists()


def test_bad_report_file(tmp_path):
    bad = tmp_path / "r.json"
    bad.write_text('{"hello": 1}')
    r = run("report", bad, "--out", tmp_path / "o")
    assert r.exit_code == 2 and "not a report of postcal solve" in r.output


def _browser() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def test_html_page_in_headless_chromium(direct, tmp_path):
    import os

    if _browser() is None:
        if os.environ.get("POSTCAL_REQUIRE_BROWSER"):  # set by .ci/run, which installs it
            pytest.fail("Chromium is required here but not installed")
        pytest.skip("no Chromium on this machine (.ci/run installs it)")
    shot = tmp_path / "shot.png"
    subprocess.run([_browser(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                    "--no-first-run", "--disable-background-networking",
                    "--disable-component-update", "--disable-sync",
                    f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
                    "--window-size=1200,1600", (direct / "plots" / "report.html").as_uri()],
                   check=True, capture_output=True, timeout=120)
    from matplotlib.image import imread

    img = imread(shot)[..., :3]
    assert img.shape[:2] == (1600, 1200)
    dark = (img.mean(axis=2) < 0.6).mean()
    assert dark > 0.01 and img.std() > 0.05  # text, tables and figures: not a blank page
