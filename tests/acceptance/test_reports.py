"""Large reports: per-strip figures of a 200-strip block, and the small schema validator against
jsonschema on seeded mutants of a report."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

import postcal
from postcal.io.reportfile import report_schema
from postcal.io.schemacheck import check_schema, first_error

from ..io.test_inputs import SAMPLES, strip_report
from ..report.test_figures import run, simulated_report, with_points


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    """Reports with check and control points: samples/block (4 strips) and a simulated block
    of 50 strips."""
    d = tmp_path_factory.mktemp("direct")
    r = run("-q", "solve", SAMPLES / "block" / "block.csv", "--method", "direct", "--config",
            SAMPLES / "block" / "postcal.yaml", "--report", d / "report.json")
    assert r.exit_code == 0, r.output
    four = json.loads((d / "report.json").read_text())
    return {4: with_points(four, 60), 50: with_points(simulated_report(50), 200)}


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """The report.json of samples/strip."""
    return strip_report(tmp_path_factory.mktemp("report"))


def test_per_strip_figures_only_for_failing_strips_unless_asked(tmp_path, reports):
    from postcal.report.figures import MAX_STRIP_FIGURES
    from postcal.report.text import strip_flags

    report = {k: v for k, v in reports[50].items() if k != "adjustment"}  # as solve writes it
    # more failing strips than the cap: ten rejected by the congruency test, in this order
    failing = list(report["strips"])[::-5][:10]
    report["congruency"] = {**(report.get("congruency") or {}), "rejected": failing}
    path = tmp_path / "r.json"
    path.write_text(json.dumps(report))
    r = run("-q", "report", path, "--out", tmp_path / "o")
    assert r.exit_code == 0, r.output
    flagged = list(strip_flags(report))
    assert flagged[:10] == failing and len(flagged) > MAX_STRIP_FIGURES
    made = sorted(p.name for p in (tmp_path / "o").glob("histograms_strip_*.png"))
    assert made == sorted(f"histograms_strip_{s}.png" for s in failing[:MAX_STRIP_FIGURES])
    four = {k: v for k, v in reports[4].items() if k != "adjustment"}
    path.write_text(json.dumps(four))
    r = run("-q", "report", path, "--out", tmp_path / "all", "--per-strip")
    assert len(list((tmp_path / "all").glob("histograms_strip_*.png"))) == 4


def test_the_small_validator_agrees_with_jsonschema(report):
    """The shipped schemas use only keywords it implements; on 600 seeded mutants of a report
    it accepts exactly what jsonschema accepts."""
    jsonschema = pytest.importorskip("jsonschema")
    schema = report_schema()
    check_schema(schema)
    adjust = json.loads((Path(postcal.__file__).parent / "schema" / "adjust.schema.json").read_text())
    check_schema(adjust)
    full = jsonschema.Draft202012Validator(schema)
    assert full.is_valid(report) and first_error(report, schema) is None

    def paths(v, p=()):
        yield p
        if isinstance(v, dict):
            for k, x in v.items():
                yield from paths(x, (*p, k))
        elif isinstance(v, list):
            for i, x in enumerate(v[:2]):
                yield from paths(x, (*p, i))

    every = list(paths(report))[1:]
    rng = np.random.default_rng(24)
    values = [None, True, 0, -1, 1.5, "x", [], {}, [1, 2], {"a": 1}, 1e300, "", [[1], [1, 2]]]
    valid = 0
    for _ in range(600):
        doc = copy.deepcopy(report)
        path = every[rng.integers(len(every))]
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        u = rng.random()
        if u < 0.3 and isinstance(parent, dict):
            del parent[path[-1]]
        elif u < 0.4 and isinstance(parent, dict):
            parent["extra_field"] = 1
        else:
            parent[path[-1]] = values[rng.integers(len(values))]
        ok = full.is_valid(doc)
        valid += ok
        assert ok == (first_error(doc, schema) is None), (path, first_error(doc, schema))
    assert 20 < valid < 580  # both outcomes tested
