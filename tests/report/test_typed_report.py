"""report.json read back by one typed reader (postcal.results.report): the summary of a saved
report is the summary of the solve, a renamed key fails in the reader, and the text renderer
looks up no key of the report mapping itself."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

import postcal
from postcal.cli.wording import FLAGS
from postcal.report.text import render_adjustment, render_text, summary
from postcal.results.report import AdjustmentReport, SolveReport

ROOT = Path(__file__).resolve().parents[2]
PHOTO = ROOT / "tests" / "data" / "frozen" / "photo"


@pytest.fixture(scope="module")
def photo() -> tuple[postcal.SolveResult, dict]:
    block = postcal.read_block(PHOTO / "block.csv")
    res = postcal.solve(block, postcal.read_config(PHOTO / "postcal.yaml"),
                        control=postcal.read_control(PHOTO / "control.csv", block))
    return res, json.loads(json.dumps(res.to_dict(words=FLAGS)))  # as report.json holds it


def test_a_saved_report_reads_back_into_the_records_of_the_result(photo):
    res, doc = photo
    rep = SolveReport.from_dict(doc)
    assert rep.method == "rigorous" and rep.source == res.source
    assert rep.counts.rows == res.counts["rows"] and rep.counts.check == res.counts["check"]
    assert list(rep.strips) == list(res.strips)
    assert rep.block.sigma0 == res.block.sigma0 and rep.block.dof == res.block.dof
    assert [p.name for p in rep.block.parameters] == [p.name for p in res.block.parameters]
    assert [b.point for b in rep.blunders] == [b.point for b in res.blunders]
    assert rep.congruency is not None and rep.congruency.used == res.congruency.used
    assert rep.congruency.overall.F == res.congruency.overall.F
    assert rep.before is not None and rep.after is not None
    assert rep.after.check_points.count == len(res.adjustment_after.check_errors) > 0
    assert rep.control_tests is not None and rep.control_tests.tested == res.control_tests.tested
    assert rep.warnings == res.warnings and rep.notes == tuple(n.worded(FLAGS) for n in res.notes)


def test_the_summary_of_a_saved_report_is_the_summary_of_the_solve(photo):
    res, doc = photo
    for full in (None, True, False):
        assert render_text(doc, full, FLAGS) == summary(res, full, FLAGS)
    adjusted = res.adjustment_after
    assert render_adjustment(json.loads(json.dumps(adjusted.to_dict()))) == summary(adjusted)


@pytest.mark.parametrize("path", [("counts", "tie"), ("block", "tie_pairs"),
                                  ("congruency", "strips_used"), ("correction", "max_abs")])
def test_a_renamed_key_fails_in_the_reader(photo, path):
    _, doc = photo
    broken = json.loads(json.dumps(doc))
    parent = broken
    for key in path[:-1]:
        parent = parent[key]
    parent[path[-1] + "_renamed"] = parent.pop(path[-1])
    with pytest.raises(KeyError, match=path[-1]):
        SolveReport.from_dict(broken)
    with pytest.raises(KeyError):
        AdjustmentReport.from_dict({k: v for k, v in doc["adjustment"]["after"].items()
                                    if k != "dof"})


def test_the_text_renderer_reads_no_key_of_the_report_mapping():
    """postcal/report/text.py renders the typed records: no ``report[...]`` (nor of ``rep``,
    ``doc``, ``d``) is left in it; the reader is postcal.results.report."""
    tree = ast.parse((ROOT / "postcal" / "report" / "text.py").read_text(encoding="utf-8"))
    looked_up = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Subscript)
                 and isinstance(n.value, ast.Name) and n.value.id in ("report", "rep", "doc", "d")
                 and isinstance(n.slice, ast.Constant) and isinstance(n.slice.value, str)]
    gets = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Call)
            and isinstance(n.func, ast.Attribute) and n.func.attr == "get"
            and isinstance(n.func.value, ast.Name) and n.func.value.id in ("report", "rep", "doc")]
    assert not looked_up and not gets, (looked_up, gets)
