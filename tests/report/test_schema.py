"""The JSON reports against their JSON Schemas (postcal/schema/*.schema.json, draft 2020-12).

Every kind of report is produced and validated as written (through JSON, NaN refused): the direct
method on the samples, the rigorous method with and without control, blunders, explicitly fixed
parameters, estimated variances (global test not applicable) and ``postcal adjust --report``.
Mutated reports must fail, so that the schemas are not vacuous.
"""

from __future__ import annotations

import copy
import json
import warnings
from dataclasses import replace
from importlib import resources
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner
from jsonschema import Draft202012Validator

import postcal
from postcal import simulation
from postcal.adjustment.plain import adjust_block
from postcal.cli import main
from postcal.io.block import block_from_table
from postcal.io.writers import write_csv
from postcal.report.figure_data import report_figures
from postcal.results.records import Blunder, ComponentsRecord, Reliability, SolutionRecord, Status

ROOT = Path(__file__).resolve().parents[2]
SAMPLES = ROOT / "samples"


def _schema(name: str) -> dict:
    # read as package data: what an installed postcal ships
    text = (resources.files("postcal") / "schema" / f"{name}.schema.json").read_text(encoding="utf-8")
    return json.loads(text)


@pytest.fixture(scope="module")
def validators() -> dict[str, Draft202012Validator]:
    return {name: Draft202012Validator(_schema(name)) for name in ("report", "adjust")}


def _leaves(error):
    """The innermost errors (an anyOf/oneOf of null and an object says only 'not valid under any
    of the given schemas'): those of the branch that got deepest."""
    if not error.context:
        return [error]
    deepest = max(len(e.absolute_path) for e in error.context)
    return [leaf for e in error.context if len(e.absolute_path) == deepest for leaf in _leaves(e)]


def _errors(validator: Draft202012Validator, report: dict) -> list[str]:
    doc = json.loads(json.dumps(report, allow_nan=False))  # what write_json writes
    return [f"{'/'.join(map(str, e.absolute_path)) or '<root>'}: {e.message[:300]}"
            for top in validator.iter_errors(doc) for e in _leaves(top)]


def assert_valid(validator: Draft202012Validator, report: dict) -> None:
    errors = _errors(validator, report)
    assert not errors, "report does not match its schema:\n" + "\n".join(errors[:20])


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _quiet_solve(block, cfg, **kw) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the warnings are in the report
        res = postcal.solve(block, cfg, **kw)
    return res.to_dict(report_figures(block, res))  # as report.json: with the figure data


@pytest.fixture(scope="module")
def photo():
    """A small photo-simulated block: 2 strips of 8 photos, control and check points."""
    spec = simulation.SimSpec(seed=3)
    spec = replace(spec, flight=replace(spec.flight, strips=2, photos=8))
    sim = simulation.simulate(spec)
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))  # sd null: estimated
    return spec, sim, block_from_table(sim.block, "sim/block.csv"), cfg


@pytest.fixture(scope="module")
def rigorous_free(photo) -> dict:
    _, _, block, cfg = photo
    return _quiet_solve(block, cfg, method="rigorous", control=None)


@pytest.fixture(scope="module")
def direct_strip(tmp_path_factory) -> dict:
    rep = tmp_path_factory.mktemp("strip") / "report.json"
    r = run("solve", SAMPLES / "strip" / "block.csv", "--config", SAMPLES / "strip" / "postcal.yaml",
            "--method", "direct", "--report", rep)
    assert r.exit_code == 0, r.output
    return json.loads(rep.read_text())


def test_the_schemas_are_valid_draft_2020_12_and_package_data():
    for name in ("report", "adjust"):
        schema = _schema(name)
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        Draft202012Validator.check_schema(schema)
        assert schema["additionalProperties"] is False
    tomllib = pytest.importorskip("tomllib")  # Python 3.11
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "schema/*.schema.json" in data["tool"]["setuptools"]["package-data"]["postcal"]


def test_adjust_schema_and_the_adjustments_of_the_solve_report_agree():
    """adjustment.before/after of the solve report are the adjust report less three keys: the
    two schemas must describe them identically."""
    report, adjust = _schema("report"), _schema("adjust")
    inner = report["$defs"]["adjustment"]
    assert adjust["required"] == ["postcal_report", "method", "source", *inner["required"]]
    for key, sub in inner["properties"].items():
        assert adjust["properties"][key] == sub, key
    assert set(adjust["properties"]) == {"postcal_report", "method", "source", *inner["properties"]}
    for name, sub in adjust["$defs"].items():
        assert report["$defs"][name] == sub, name


def test_direct_report_of_the_strip_sample(validators, direct_strip):
    assert direct_strip["method"] == "direct" and direct_strip["congruency"] is None
    assert direct_strip["reliability"] is not None and "adjustment" not in direct_strip
    assert_valid(validators["report"], direct_strip)


def test_direct_report_of_the_block_sample(validators, tmp_path):
    rep = tmp_path / "report.json"
    r = run("solve", SAMPLES / "block" / "block.csv", "--config", SAMPLES / "block" / "postcal.yaml",
            "--method", "direct", "--report", rep)
    assert r.exit_code == 0, r.output
    report = json.loads(rep.read_text())
    assert report["congruency"] is not None and len(report["strips"]) > 1
    assert_valid(validators["report"], report)


@pytest.mark.parametrize("sd", ["given", "estimated"])
def test_rigorous_report_with_control(validators, photo, sd):
    spec, sim, block, cfg = photo
    if sd == "given":
        cfg = cfg.with_overrides(model={"sd_xy": spec.formation.model_sd_xy,
                                        "sd_z": spec.formation.model_sd_z},
                                 camera={"image_sd": 0})
    report = _quiet_solve(block, cfg, method="rigorous", control=sim.control_points())
    assert report["adjustment"]["after"]["datum"] == "control"
    assert report["check_points"]["count"] > 0 and report["check_points"]["rmse_after"] is not None
    assert (report["variance_components"] is None) == (sd == "given")
    assert report["block"]["global_test"]["applicable"] is (sd == "given")
    assert_valid(validators["report"], report)


def test_rigorous_report_without_control_not_estimable_and_no_global_test(validators, rigorous_free):
    """Free datum, sd not given: some parameters not estimable, the global test not applicable."""
    report = rigorous_free
    assert report["adjustment"]["before"]["datum"] == "free"
    assert report["check_points"]["rmse_before"] is None
    statuses = {p["status"] for p in report["block"]["parameters"].values()}
    assert {"estimated", "not_estimable"} <= statuses
    test = report["block"]["global_test"]
    assert test["applicable"] is False and test["passed"] is None
    assert_valid(validators["report"], report)


def test_estimated_variances_direct_global_test_not_applicable(validators, photo):
    _, _, block, cfg = photo
    report = _quiet_solve(block, cfg, method="direct")
    test = report["block"]["global_test"]
    assert test["applicable"] is False and test["p_value"] is None and "statistic" in test
    assert {"block", "congruency"} <= set(report["variance_components"])
    assert_valid(validators["report"], report)


@pytest.fixture(scope="module")
def blunder_photo(photo):
    """The same block with gross errors in 2 % of the image measurements."""
    spec, _, _, cfg = photo
    sim = simulation.simulate(replace(spec, errors=replace(spec.errors, blunder_share=0.02)))
    return sim, block_from_table(sim.block, "sim/blunders.csv"), cfg


@pytest.fixture(scope="module")
def blunder_reports(blunder_photo) -> dict[str, dict]:
    sim, block, cfg = blunder_photo
    return {method: _quiet_solve(block, cfg, method=method,
                                 control=sim.control_points() if method == "rigorous" else None)
            for method in ("direct", "rigorous")}


@pytest.mark.parametrize("method", ["direct", "rigorous"])
def test_report_with_blunders(validators, blunder_reports, method):
    report = blunder_reports[method]
    assert report["blunders"], "the simulated gross errors were not found"
    assert_valid(validators["report"], report)


def _read_back(report: dict) -> set[str]:
    """Every typed record of a report read back from its JSON form gives that form again;
    returns the statuses seen."""
    doc = json.loads(json.dumps(report, allow_nan=False))
    seen = set()
    for sol in [doc["block"], *doc["strips"].values()]:
        rec = SolutionRecord.from_dict(sol)
        assert [p.name for p in rec.parameters] == list(sol["parameters"])
        for p in rec.parameters:
            assert p.to_dict() == sol["parameters"][p.name]
            seen.add(p.status.value)
            # the status says what the name says: pd, ps derived; several rows tied
            if p.name[:2] in ("pd", "ps") and p.value is not None:
                assert p.status is Status.DERIVED and p.significant is None
            elif p.value is not None and p.name[:2] in ("pa", "pb") and len(p.name) > 3:
                assert p.status is Status.TIED
            assert p.status.has_value == (p.value is not None)
        if sol.get("global_test") is not None:
            assert rec.global_test is not None and rec.global_test.to_dict() == sol["global_test"]
    assert [Blunder.from_dict(b).to_dict() for b in doc["blunders"]] == doc["blunders"]
    if doc["reliability"] is not None:
        assert Reliability.from_dict(doc["reliability"]).to_dict() == doc["reliability"]
    for vc in (doc["variance_components"] or {}).values():
        assert ComponentsRecord.from_dict(vc).to_dict() == vc
    return seen


def test_typed_records_read_back_every_kind_of_report(request):
    """The records the summary, the HTML page and the figures read (postcal.results.records) lose
    nothing of report.json, for every kind of report; tied and derived parameters have a
    status of their own."""
    seen: set[str] = set()
    for name in ("direct_strip", "rigorous_free", "blunder_reports"):
        value = request.getfixturevalue(name)
        for report in (value.values() if name == "blunder_reports" else [value]):
            seen |= _read_back(report)
    assert {"estimated", "tied", "derived", "not_estimable"} <= seen


def test_report_of_robust_reweighting(validators, blunder_photo):
    """Robust weights instead of snooping: blunders from the weights, no reliability."""
    _, block, cfg = blunder_photo
    report = _quiet_solve(block, cfg.with_overrides(estimation={"robust": "danish"}), method="direct")
    assert report["reliability"] is None and report["config"]["estimation"]["robust"] == "danish"
    assert_valid(validators["report"], report)


def test_report_with_fixed_parameters(validators, tmp_path):
    rep = tmp_path / "report.json"
    r = run("solve", SAMPLES / "strip" / "block.csv", "--config", SAMPLES / "strip" / "postcal.yaml",
            "--method", "direct", "--params", "phi1,kappa1,omega2,pa2", "--report", rep)
    assert r.exit_code == 0, r.output
    report = json.loads(rep.read_text())
    assert report["block"]["parameters"]["pa1"]["status"] == "fixed"
    assert report["config"]["estimation"]["params"] == ["phi1", "kappa1", "omega2", "pa2"]
    assert_valid(validators["report"], report)


@pytest.mark.parametrize("control", [True, False])
def test_adjust_report(validators, photo, tmp_path, control):
    spec, sim, _, _ = photo
    write_csv(tmp_path / "block.csv", sim.block)
    write_csv(tmp_path / "control.csv", sim.control)
    (tmp_path / "postcal.yaml").write_text(yaml.safe_dump(simulation.postcal_yaml(spec)))
    rep = tmp_path / "adjust.json"
    args = ["adjust", tmp_path / "block.csv", "--config", tmp_path / "postcal.yaml", "--report", rep]
    if control:
        args += ["--control", tmp_path / "control.csv"]
    r = run(*args)
    assert r.exit_code == 0, r.output
    report = json.loads(rep.read_text())
    assert report["datum"] == ("control" if control else "free")
    assert bool(report["control_residuals"]) is control
    assert_valid(validators["adjust"], report)


def test_adjust_report_with_an_uncontrolled_coordinate(validators, photo):
    """Height-only control points: null in control_residuals."""
    _, sim, block, cfg = photo
    report = adjust_block(block, sim.control_points(), cfg).to_dict()
    assert any(None in v for v in report["control_residuals"].values())
    assert_valid(validators["adjust"], report)


def _set(path: str, value):
    def mutate(report: dict) -> None:
        keys = [int(k) if k.isdigit() else k for k in path.split("/")]
        node = report
        for key in keys[:-1]:
            node = node[key]
        last = keys[-1]
        if value is KeyError:
            del node[last]
        else:
            node[last] = value
    return mutate


SOLVE_MUTATIONS = {
    "unexpected top-level key": _set("extra", 1),
    "version": _set("postcal_report", 2),
    "method": _set("method", "adjust"),
    "missing key": _set("block/sigma0", KeyError),
    "value as text": _set("block/parameters/phi1/value", "0.001"),
    "status": _set("block/parameters/phi1/status", "unknown"),
    "unit": _set("block/parameters/phi1/unit", "mgon"),
    "unexpected parameter key": _set("block/parameters/phi1/unit_display", "mgon"),
    "unknown parameter name": _set("block/parameters/phi9", {"value": 0.0, "sigma": 0.0, "unit": "rad",
                                                             "status": "estimated"}),
    "not estimable with a value": _set("block/parameters/pa1/value", 0.0),
    "dof negative": _set("block/dof", -1),
    "dof float": _set("block/dof", 1.5),
    "rms without z": _set("block/rms_after/z", KeyError),
    "applicable test without p": _set("block/global_test/p_value", None),
    "unexpected global test key": _set("block/global_test/chi2", 1.0),
    "config key": _set("config/estimation/snoping", True),
    "config enum": _set("config/estimation/pairs", "cross-strip"),
    "correction set": _set("correction/parameters", "model"),
    "adjustment in a direct report": _set("adjustment", {"before": {}, "after": {}}),
    "null counts": _set("counts", None),
    "short histogram bins": _set("figures/junctions/bins/DY2", [0.0, 1.0]),
    "unexpected junction quantity": _set("figures/junctions/block/DZ2", {"before": [0], "after": [0],
                                                                       "predicted_mean": None}),
    "notes not text": _set("notes/0", 1),
}


@pytest.mark.parametrize("name", sorted(SOLVE_MUTATIONS))
def test_a_mutated_solve_report_fails(validators, direct_strip, name):
    assert direct_strip["block"]["parameters"]["pa1"]["status"] == "not_estimable"  # the premise
    report = copy.deepcopy(direct_strip)
    SOLVE_MUTATIONS[name](report)
    assert _errors(validators["report"], report), f"{name}: the schema accepts it"


RIGOROUS_MUTATIONS = {
    "reliability in a rigorous report": _set("reliability", {}),
    "missing check points": _set("check_points", KeyError),
    "datum": _set("adjustment/after/datum", "fixed"),
    "control residual of two": _set("adjustment/after/control_residuals", {"P": [0.0, None]}),
    "not applicable but passed": _set("block/global_test/passed", True),
    "component key": _set("variance_components/block/sd_xy_sd_m", 0.01),
}


@pytest.mark.parametrize("name", sorted(RIGOROUS_MUTATIONS))
def test_a_mutated_rigorous_report_fails(validators, rigorous_free, name):
    report = copy.deepcopy(rigorous_free)
    RIGOROUS_MUTATIONS[name](report)
    assert _errors(validators["report"], report), f"{name}: the schema accepts it"


def test_a_mutated_adjust_report_fails(validators, photo):
    _, sim, block, cfg = photo
    good = adjust_block(block, sim.control_points(), cfg).to_dict()
    assert not _errors(validators["adjust"], good)
    for mutate in (_set("extra", 1), _set("method", "rigorous"), _set("converged", "yes"),
                   _set("counts/check", 3), _set("check_points/rmse", {"x": 0.0, "y": 0.0}),
                   _set("residual_rms", [0.0, 0.0, 0.0]), _set("source", KeyError)):
        report = copy.deepcopy(good)
        mutate(report)
        assert _errors(validators["adjust"], report), "the schema accepts a mutated adjust report"


def test_junction_histograms_per_strip_equal_the_histograms_of_each_strip_alone():
    """The per-strip histograms of report.json (one bincount over strip and bin) against each
    strip's values binned on their own, on strips of uneven size with values outside the bins."""
    import numpy as np

    from postcal.report.figure_data import HISTOGRAM_BINS, junction_histograms, unpack_hist

    rng = np.random.default_rng(5)
    strips = rng.choice(["S10", "S2", "S3", "empty-free"], size=3000, p=[0.6, 0.3, 0.09, 0.01])
    j = {"strip": strips.tolist(), "unit": "m",
         "before": {"dz": (rng.standard_t(3, 3000) * 0.02).tolist()},
         "after": {"dz": (rng.standard_normal(3000) * 0.01).tolist()},
         "predicted": {"dz": (rng.standard_normal(3000) * 0.005).tolist()}}
    h = junction_histograms(j)
    edges = np.asarray(h["bins"]["dz"])
    assert len(h["strips"]) == 4 and h["triplets"] == 3000
    for sid in set(strips.tolist()):
        m = strips == sid
        for when in ("before", "after"):
            v = np.asarray(j[when]["dz"])[m]
            idx = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, HISTOGRAM_BINS - 1)
            want = np.bincount(idx, minlength=HISTOGRAM_BINS)
            got = unpack_hist(h["strips"][sid]["dz"][when], HISTOGRAM_BINS)
            assert (got == want).all(), (sid, when)
        assert h["strips"][sid]["triplets"] == int(m.sum())
        mean = np.asarray(j["predicted"]["dz"])[m].mean()
        assert h["strips"][sid]["dz"]["predicted_mean"] == pytest.approx(mean, rel=1e-5)
    total = sum(unpack_hist(h["strips"][s]["dz"]["before"], HISTOGRAM_BINS) for s in h["strips"])
    assert (total == unpack_hist(h["block"]["dz"]["before"], HISTOGRAM_BINS)).all()
