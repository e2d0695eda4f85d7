"""The photo simulator: relative orientation and intersection against exact synthetic cases."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

import postcal
from postcal import simulation
from postcal.core.rotations import rodrigues
from postcal.errors import InputError

warnings.simplefilter("ignore", postcal.PostcalWarning)

F = 152.0


def _pair(theta_true, n=12, seed=0):
    """Image coordinates of ground points in a left photo at the origin and a right photo at
    (b, 0, 0), both oriented by the symmetric parameters ``theta_true``."""
    rng = np.random.default_rng(seed)
    b, H = 920.0, 1520.0
    P = np.column_stack([rng.uniform(-200, 1100, n), rng.uniform(-900, 900, n),
                         -H + rng.normal(0, 40, n)])
    left, right = simulation.bundle_rotvecs(np.atleast_2d(theta_true))
    RL, RR = rodrigues(left)[0], rodrigues(right)[0]
    xl = simulation.project(np.zeros((n, 3)), np.repeat(RL[None], n, 0), P, F)
    xr = simulation.project(np.tile([b, 0, 0], (n, 1)), np.repeat(RR[None], n, 0), P, F)
    return P, xl, xr, b


def test_relative_orientation_recovers_known_angles():
    theta = np.array([0.012, -0.008, -0.015, 0.02, 0.011])  # about 1 gon each
    P, xl, xr, b = _pair(theta)
    est = simulation.relative_orientation(np.zeros(len(P), dtype=int), xl, xr, F, 1)
    assert np.abs(est[0] - theta).max() < 1e-10


def test_intersection_reproduces_the_points():
    theta = np.array([0.01, 0.005, -0.01, 0.015, -0.02])
    P, xl, xr, b = _pair(theta, seed=3)
    model = np.zeros(len(P), dtype=int)
    for conv in ("left", "mean"):
        q = simulation.intersect(theta[None], model, xl, xr, F, b, conv)
        assert np.abs(q - P).max() < 1e-6


def test_orientation_errors_in_model_parameters():
    """A small error added to the angles is returned as that error (first order)."""
    theta = np.array([0.01, -0.02, 0.015, 0.01, -0.012])
    err = np.array([3e-4, -2e-4, 1.5e-4, 2.5e-4, -1.8e-4])
    got = simulation.ro_errors((theta + err)[None], theta[None])[0]
    assert np.abs(got - err).max() < 0.03 * np.abs(err).max()


def _spec(**kw):
    spec = simulation.SimSpec(seed=2)
    return replace(spec, **kw)


def test_error_free_block_adjusts_to_the_truth():
    spec = _spec().without_systematic_errors()
    spec = replace(spec, errors=replace(spec.errors, noise=0.0),
                   formation=replace(spec.formation, control_sd=1e-6))  # exact control
    sim = simulation.simulate(spec)
    assert max(sim.adjustment.check_rmse) < 1e-4
    assert sim.adjustment.sigma0 < 1e-4
    rows = sim.block[sim.block["kind"] != "pc"]
    truth = np.array([sim.truth["points"][p] for p in rows["point"]])
    assert np.abs(rows[["x", "y", "z"]].to_numpy() - truth).max() < 1e-3


def test_truth_holds_the_orientation_bias():
    spec = _spec().without_systematic_errors()
    bias = (300.0, -200.0, 150.0, 250.0, -180.0)
    spec = replace(spec, formation=replace(spec.formation, ro_bias=bias))
    truth = simulation.simulate(spec).truth["parameters"]
    got = np.array([truth[n] for n in simulation.RO]) * 1e6
    assert np.abs(got - np.array(bias)).max() < 0.03 * 300
    assert all(truth[n] == 0 for n in ("pa1", "pa2", "pb1"))


def test_same_seed_same_noise_with_or_without_systematic_errors():
    spec = _spec()
    a, b = simulation.simulate(spec), simulation.simulate(spec.without_systematic_errors())
    assert list(a.block["point"]) == list(b.block["point"])
    assert not np.allclose(a.block[["x", "y", "z"]], b.block[["x", "y", "z"]])
    c = simulation.simulate(spec.without_systematic_errors())
    assert np.array_equal(b.block[["x", "y", "z"]], c.block[["x", "y", "z"]])


def test_layout_control_and_check_points():
    sim = simulation.simulate(_spec())
    kinds = sim.block.groupby("kind")["point"].nunique()
    assert kinds["control"] >= 8 and kinds["check"] >= 4
    ctrl = sim.control.set_index("point")
    height_only = ctrl[ctrl["sx"] == ""]
    assert len(height_only) > 0 and (height_only["sz"] != "").all()
    # every model has its two projection centres and shares one photo with the next
    models = sim.block.groupby("model")
    assert (models.apply(lambda g: (g["kind"] == "pc").sum()) == 2).all()


@pytest.mark.parametrize("data, message", [
    ({"flight": {"strip": 2}}, "unknown key flight.strip"),
    ({"flights": {}}, "unknown section"),
    ({"flight": {"photos": "ten"}}, "whole number"),
    ({"flight": {"forward_overlap": 0.8}}, "forward_overlap"),
    ({"errors": {"p": [[1, 2], [3, 4]]}}, "shaped like"),
    ({"points": {"rows": 4}}, "rows must be 3 or 5"),
])
def test_bad_settings(data, message):
    with pytest.raises(InputError, match=message):
        simulation.spec_from_mapping(data)
