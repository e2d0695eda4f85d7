"""Combinations named as such (issue 28): on samples/block (free datum, default run) phi2 and
every other estimate that absorbs base parameters held at 0 is ``combined``, with its estimand
in named terms, in the summary, report.json and report.html; the estimand evaluated at the
truth of the sample is what the value estimates, while the parameter alone is far off; the
datum note names what this run leaves undetermined, never an estimated parameter."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from click.testing import CliRunner

from postcal.cli import main
from postcal.io.reportfile import report_schema
from postcal.io.schemacheck import first_error
from postcal.report.html import html_page

from ..fit.test_selection import estimand_terms

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "block"
MGON = 400_000.0 / (2 * math.pi)


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    out = tmp_path_factory.mktemp("combined") / "report.json"
    r = CliRunner().invoke(main, ["solve", str(SAMPLE / "block.csv"), "--config",
                                  str(SAMPLE / "postcal.yaml"), "--report", str(out)])
    assert r.exit_code == 0, r.output
    return r.stdout, json.loads(out.read_text())


def _display(name: str, value: float) -> float:
    return value * MGON if name[:2] not in ("pa", "pb", "pd", "ps") else value


def test_the_absorbing_estimates_are_combined_and_their_estimands_hold(solved):
    _, report = solved
    truth = json.loads((SAMPLE / "truth.json").read_text())["parameters"]
    params = report["block"]["parameters"]
    combined = {n: p for n, p in params.items() if p["status"] == "combined"}
    assert {"phi2", "omega2", "pa2"} <= set(combined), sorted(combined)
    for name, p in params.items():
        if p["status"] not in ("estimated", "combined"):
            continue
        value, sd = _display(name, p["value"]), _display(name, p["sigma"])
        alone = (value - _display(name, truth[name])) / sd
        if p["status"] == "estimated":
            assert abs(alone) < 4, (name, alone)  # an estimate of the parameter itself
            continue
        head, terms = estimand_terms(p["estimand"])
        assert head == name and set(p["absorbs"]) == set(terms), p
        expected = _display(name, truth[name]) + sum(g * _display(b, truth[b])
                                                     for b, g in terms.items())
        # the printed coefficients have two digits: 1 % of each term besides the sd
        slack = 0.01 * sum(abs(g * _display(b, truth[b])) for b, g in terms.items())
        assert abs(value - expected) < 4 * sd + slack, (name, value, expected, sd)
    # phi2 alone is 9.55 mgon, its value 18.02: 22 sd off; the combination is within 2
    assert abs(_display("phi2", params["phi2"]["value"] - truth["phi2"])) > 20 * \
        _display("phi2", params["phi2"]["sigma"])
    assert combined["phi2"]["estimand"] == "phi2 + 0.57 mgon/um x (pa1 + pa3)"


def test_summary_html_and_schema_carry_the_combination(solved):
    text, report = solved
    assert first_error(report, report_schema()) is None
    table = text[text.index("[[Parameters]]"):text.index("[[Correlations]]")]
    lines = table.splitlines()
    for name, p in report["block"]["parameters"].items():
        if p["status"] != "combined":
            continue
        row = next(i for i, line in enumerate(lines) if line.split()[:1] == [name])
        assert lines[row].rstrip().endswith("combined"), lines[row]
        assert f"estimates {p['estimand']}" in " ".join(x.strip() for x in lines[row + 1:row + 3])
    page = html_page(report, [], SAMPLE)
    assert "<td>combined</td>" in page
    assert "estimates phi2 + 0.57 mgon/um x (pa1 + pa3), not phi2 alone: pa1, pa3 are held at 0" \
        in page


def test_the_datum_note_names_what_this_run_leaves_undetermined(solved):
    _, report = solved
    note = next(n for n in report["notes"] if n.startswith("datum: free"))
    params = report["block"]["parameters"]
    lost = [n for n, p in params.items() if p["status"] == "not_estimable"]
    assert f"{', '.join(lost)} are not determined here" in note, note
    head = note.split(" are not determined")[0]
    for name, p in params.items():  # an estimated parameter is never said to be undetermined
        if p["status"] in ("estimated", "combined"):
            assert name not in head.split(", ") and f" {name} " not in f" {head} ", (name, note)
    assert "phi2, omega2, pa2 absorb pa1, pa3: status combined" in note
