"""Right answers by default: the method that runs, what it says, the sd vocabulary, the flight."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import postcal
from postcal import simulation
from postcal.cli import main
from postcal.core.design import tie_pairs
from postcal.io.block import block_from_table

SAMPLES = Path(__file__).resolve().parents[2] / "samples"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def photo_block():
    spec = simulation.SimSpec(seed=3)
    spec = replace(spec, flight=replace(spec.flight, strips=2, photos=8),
                   errors=replace(spec.errors, noise=3.0))
    sim = simulation.simulate(spec)
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    return block_from_table(sim.block, "sim/block.csv"), sim.control_points(), cfg


def test_solve_runs_the_rigorous_method_by_default_and_says_why(tmp_path):
    rep = tmp_path / "r.json"
    r = run("solve", SAMPLES / "strip" / "block.csv", "--config", SAMPLES / "strip" / "postcal.yaml",
            "--report", rep)
    assert r.exit_code == 0, r.output
    report = json.loads(rep.read_text())
    assert report["method"] == "rigorous"
    assert any(n.startswith("method: rigorous") for n in report["notes"])
    # no control on one strip: the summary says what is lost and what control would buy
    free = [n for n in report["notes"] if n.startswith("datum: free")]
    assert free and "phi2" in free[0] and "--control" in free[0]
    assert report["block"]["parameters"]["phi2"]["status"] == "not_estimable"
    assert "datum: free" in r.output


def test_direct_method_is_named_and_noted():
    block = postcal.read_block(SAMPLES / "strip" / "block.csv")
    cfg = postcal.read_config(SAMPLES / "strip" / "postcal.yaml")
    res = postcal.solve(block, cfg, method="direct")
    assert res.method == "direct" and res.notes[0].text.startswith("method: direct")


def test_after_means_after_for_the_rigorous_method(photo_block):
    """The discrepancy RMS after is that of the corrected block re-adjusted (the numbers of the
    re-adjustment), computed here independently from the re-adjusted coordinates."""
    block, ctrl, cfg = photo_block
    res = postcal.solve(block, cfg.with_overrides(estimation={"snooping": False}), control=ctrl)
    T = res.adjustment_after.transformed
    pairs = tie_pairs(block)
    same = pairs.same_strip
    D = T[pairs.row_a[same]] - T[pairs.row_b[same]]
    rms = np.sqrt(np.mean(D ** 2, axis=0))
    assert np.allclose(res.block.rms_after, rms, rtol=1e-6)
    # and the correction helps: the re-adjusted discrepancies are smaller than the input's
    assert (np.array(res.block.rms_after) < np.array(res.block.rms_before)).all()


def test_old_sd_keys_are_refused_with_where_they_went():
    for text, new in (({"estimation": {"sd_xy": 0.03}}, "model.sd_xy"),
                      ({"adjustment": {"sd_z": 0.1}}, "model.sd_z"),
                      ({"estimation": {"variance_components": True}}, "estimated")):
        with pytest.raises(postcal.InputError, match=new):
            postcal.config_from_mapping(text)


def test_predict_and_solve_read_the_same_sd():
    """predict block needs the sd of one model coordinate, the keys solve reads (no silent
    sqrt(2) conversion between two sets of keys)."""
    block = postcal.read_block(SAMPLES / "strip" / "block.csv")
    cfg = postcal.read_config(SAMPLES / "strip" / "postcal.yaml")
    assert cfg.model.sd_xy == 0.02 and cfg.model.sd_z == 0.03
    p1 = postcal.predict_block(block, cfg, rigorous=False)
    p2 = postcal.predict_block(block, cfg.with_overrides(model={"sd_xy": 0.04, "sd_z": 0.06}),
                               rigorous=False)
    assert p2.direct.sd["phi1"] == pytest.approx(2 * p1.direct.sd["phi1"], rel=1e-9)
    with pytest.raises(postcal.InputError, match="model.sd_xy"):
        postcal.predict_block(block, cfg.with_overrides(model={"sd_xy": None}), rigorous=False)


def test_flight_direction_and_photo_order_are_reported():
    block = postcal.read_block(SAMPLES / "block" / "block.csv")
    cfg = postcal.read_config(SAMPLES / "block" / "postcal.yaml")
    res = postcal.solve(block, cfg, method="direct")
    flights = res.flights
    assert set(flights) == {str(s) for s in block.strip_ids}
    az = np.array([f["azimuth_deg"] for f in flights.values()])
    # samples/block: strips flown in alternate directions at azimuth 35 deg from ground x,
    # i.e. 55 deg clockwise from +y, and back (235 deg)
    assert np.allclose(np.sort(az) % 180, 55.0, atol=1.0)
    assert len({round(a) for a in az}) == 2
    first = flights[str(block.strip_ids[0])]
    pid = block.point_ids[block.row_point]
    assert first["first_photo"] == str(pid[block.left_pc_row[0]])
    assert any(n.text.startswith("flight directions") for n in res.notes)


def test_leakage_note_predicts_the_shift_of_the_estimates():
    """With pa1 = pa3 = 8 um left out of the parameter list (noise-free block), each estimate
    is off its true value by the g b its note states (2 significant digits)."""
    import re

    from postcal.simulation import BlockSpec

    from ..conftest import TRUE, block_of, config_for

    spec = BlockSpec(strips=3, photos=8, params=TRUE, seed=4, relief=20.0)
    block, truth, _ = block_of(spec)
    truth = truth["parameters"]
    names = "phi1,kappa1,phi2,omega2,kappa2,pa2"
    res = postcal.solve(block, config_for(spec, pairs="all", params=names), method="direct")
    checked, largest = 0, 0.0
    for p in res.block.parameters:
        if not p.status.is_unknown or "absorbs" not in p.note:
            continue
        shift, size = 0.0, 0.0
        for g, unit, b in re.findall(r"([+-][0-9.e+-]+) \S+ per (\S+) of (\w+)", p.note):
            shift += float(g) * truth.get(b, 0.0)  # p terms per um; angles would need units
            size += abs(float(g) * truth.get(b, 0.0))
            assert unit == "um"
        value = p.value * (200e3 / np.pi if p.unit == "rad" else 1.0)
        true = truth[p.name] * (200e3 / np.pi if p.unit == "rad" else 1.0)
        # g is printed to 2 significant digits: 1 % of each term
        assert value == pytest.approx(true + shift, abs=0.01 * size + 2e-3)
        checked += 1
        largest = max(largest, abs(value - true))
    assert checked >= 2 and largest > 5  # pa2 is off by (pa1 + pa3) / 2 = 8 um, as its note says


def test_predict_a_planned_block_takes_the_sd_of_the_simulation():
    r = run("predict", "block", "--sim", SAMPLES / "photo" / "sim.yaml")
    assert r.exit_code == 0, r.output
    assert "model.sd_xy" in r.output and "[[Direct method]]" in r.output
