"""One parameter set per geometry and control (the fast check; tests/acceptance/
test_one_parameter_set.py has the 8 seeds of 3 x 10 photos formed by ``postcal form``): the
rigorous solve decides what is estimable on the normal equations with the a priori weights, so a
block formed from photos gets the same parameters and the same relative singular values with
the photo-level image noise (form's ``image_sd`` column) and without it, and the noise-free
block of the same flight the same parameter set."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

import postcal
from postcal import simulation
from postcal.config import START_SD_XY, START_SD_Z
from postcal.core.block import IMAGE_SD_COLUMN as RECORD
from postcal.formation import form, inputs
from postcal.formation.camera import InteriorOrientation
from postcal.io.block import block_from_table

pytestmark = pytest.mark.filterwarnings("ignore::postcal.PostcalWarning")
F = 152.0
SD = 0.003  # mm, the image noise


def _formed(noise: float, seed: int = 4):
    """A block of 3 strips x 6 photos formed from one measurement per photo and point with the
    systematic image errors of the simulator and ``noise`` (mm), its control and configuration."""
    spec = simulation.SimSpec(seed=seed)
    spec = replace(spec, flight=replace(spec.flight, strips=3, photos=6),
                   formation=replace(spec.formation, ro_bias=(0.0,) * 5))
    sim = simulation.simulate(spec)
    lay = simulation.photo_layout(spec, np.random.default_rng(spec.seed))
    ip, jp, xy = simulation.photo_measurements(spec, lay)
    xy = xy + simulation.image_errors(xy, spec.errors, spec.x_node, spec.y_node)
    xy = xy + np.random.default_rng(seed + 100).normal(0, 1, xy.shape) * noise
    meas = inputs.Measurements("m", np.array(lay.photo_ids, dtype=object)[ip],
                               np.array(lay.point_ids, dtype=object)[jp], xy,
                               np.full(ip.size, SD), np.arange(ip.size) + 2)
    kinds = {p: ("check" if r == "check" else "control") for p, r in zip(lay.point_ids, lay.role)
             if r != "tie"}
    result = form.form_block(meas, InteriorOrientation("c", F), simulation.flight_of(lay),
                             form.FormSettings(snooping=False), (kinds, {}))
    table = result.block.astype({"x": float, "y": float, "z": float})
    table[RECORD] = table[RECORD].map(lambda v: f"{v:g}")
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    return block_from_table(table, "formed"), sim.control_points(), cfg


def _solved(block, control, cfg):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = postcal.solve(block, cfg, control=control)
    names = tuple(p.name for p in r.block.parameters if p.status.is_unknown)
    return names, r.block.estimate.singular_values, r


@pytest.fixture(scope="module")
def runs():
    block, control, cfg = _formed(SD)
    clean, control_c, _ = _formed(0.0)
    return {"photo": _solved(block, control, cfg),
            "model": _solved(replace(block, table=block.table.drop(columns=RECORD)), control, cfg),
            "given": _solved(block, control, cfg.with_overrides(
                model={"sd_xy": START_SD_XY, "sd_z": START_SD_Z})),
            "clean": _solved(clean, control_c, cfg)}


def test_the_stochastic_model_does_not_change_the_parameter_set(runs):
    names, sv, r = runs["photo"]
    assert r.variance_components["block"].image_sd_mm is not None  # the photo-level model ran
    assert {"phi1", "kappa1", "phi2", "omega2", "kappa2"} <= set(names), names
    for other in ("model", "given", "clean"):
        assert runs[other][0] == names, (other, runs[other][0], names)
    # the same a priori normals: the singular values agree to the linearisation point (on the
    # data-weighted photo-level normals they were 0.03-0.2 against 0.13-0.9)
    np.testing.assert_allclose(runs["model"][1], sv, rtol=2e-3)
    np.testing.assert_allclose(runs["given"][1], sv, rtol=2e-3)
    np.testing.assert_allclose(runs["clean"][1], sv, rtol=2e-2)


def test_the_photo_level_sd_still_come_from_the_photo_level_normals(runs):
    """The a priori normals decide the set only: the estimates and sd are those of the
    photo-level normal equations (phi1's sd a fraction of the model-level one)."""
    photo = {p.name: p for p in runs["photo"][2].block.parameters}
    model = {p.name: p for p in runs["model"][2].block.parameters}
    assert photo["phi1"].sigma < model["phi1"].sigma / 4, (photo["phi1"], model["phi1"])
