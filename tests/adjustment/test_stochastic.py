"""The image-noise stochastic model (postcal.adjustment.stochastic) against independent computations."""

from __future__ import annotations

import numpy as np
import pytest

import postcal
from postcal.adjustment.stochastic import (
    S,
    image_noise,
    intersection_jacobian,
    model_covariance,
    tangent_jacobian,
)
from postcal.core.design import ground_jacobian
from postcal.core.geometry import build_geometry
from postcal.simulation import BlockSpec

from ..conftest import block_of, config_for


@pytest.fixture(scope="module")
def model():
    spec = BlockSpec(strips=1, photos=4, relief=40.0, seed=3)
    block, _, _ = block_of(spec)
    cfg = config_for(spec)
    geom = build_geometry(block, cfg.camera.focal_length, cfg.p_field)
    return block, geom, spec


def test_ro_loading_is_the_jacobian_of_the_deformation(model):
    """C = A J_t, rotated to the ground, equals the RO columns of the deformation Jacobian."""
    block, geom, spec = model
    A = intersection_jacobian(geom.mL, geom.nL, geom.mR, geom.nR, geom.h, geom.t, spec.y_convention)
    C = geom.R[block.row_model] @ (A @ tangent_jacobian(geom.mL, geom.nL, geom.mR, geom.nR))
    J = ground_jacobian(geom, block, spec.y_convention)[:, :, :5]
    act = geom.active
    assert np.allclose(C[act], J[act], rtol=1e-9, atol=1e-9 * np.abs(J).max())


def _exact_covariance(geom, rows, y_convention):
    """Linear propagation written out: X = A e + C rho(e), rho = -(B^T B)^-1 B^T S e (unit sd)."""
    A = intersection_jacobian(geom.mL[rows], geom.nL[rows], geom.mR[rows], geom.nR[rows],
                              geom.h[rows], geom.t[rows], y_convention)
    C = A @ tangent_jacobian(geom.mL[rows], geom.nL[rows], geom.mR[rows], geom.nR[rows])
    n = rows.size
    B = np.column_stack([-geom.mL[rows] * geom.nL[rows], -geom.mL[rows], geom.mR[rows] * geom.nR[rows],
                         1 + geom.nR[rows] ** 2, geom.mR[rows]])
    Sfull = np.zeros((n, 4 * n))
    Afull = np.zeros((3 * n, 4 * n))
    for i in range(n):
        Sfull[i, 4 * i:4 * i + 4] = S
        Afull[3 * i:3 * i + 3, 4 * i:4 * i + 4] = A[i]
    rho = -np.linalg.solve(B.T @ B, B.T @ Sfull)  # (5, 4n)
    Map = Afull + C.reshape(3 * n, 5) @ rho
    return Map @ Map.T, Map


def test_split_keeps_the_point_blocks_and_the_ro_part_exactly(model):
    """The per-point blocks of the exact model covariance equal R_P + L_P (2 N^-1) L_P^T, and the
    exact covariance minus the split is only the neglected off-diagonal r-part."""
    block, geom, spec = model
    noise = image_noise(geom, block.row_model, block.n_models, spec.y_convention)
    k = 1
    rows = np.flatnonzero((block.row_model == k) & geom.active)
    exact, _ = _exact_covariance(geom, rows, spec.y_convention)
    Rot = geom.R[k]
    big = np.kron(np.eye(rows.size), Rot)
    exact_g = big @ exact @ big.T
    split = model_covariance(noise, rows, k)
    scale = np.abs(exact_g).max()
    for i in range(rows.size):
        blk = slice(3 * i, 3 * i + 3)
        assert np.allclose(split[blk, blk], exact_g[blk, blk], atol=1e-9 * scale)
    off = np.abs(split - exact_g).max()
    assert 0 < off < 0.5 * scale  # the neglected part is there, and smaller than the whole


def test_monte_carlo_scatter_matches_the_point_sd(model):
    """Image noise drawn, the RO estimated by least squares from the y-parallaxes, the
    coordinates propagated: their scatter agrees with the propagated sd within 5 %."""
    block, geom, spec = model
    noise = image_noise(geom, block.row_model, block.n_models, spec.y_convention)
    k = 1
    rows = np.flatnonzero((block.row_model == k) & geom.active)
    _, Map = _exact_covariance(geom, rows, spec.y_convention)
    rng = np.random.default_rng(7)
    e = rng.standard_normal((4 * rows.size, 4000))
    X = Map @ e  # model frame
    Rot = geom.R[k]
    Xg = np.einsum("ij,pjn->pin", Rot, X.reshape(rows.size, 3, -1))
    emp = Xg.std(axis=2)
    L = noise.L[rows]
    prior = np.linalg.inv(noise.W[k])
    pred = np.sqrt(np.einsum("pii->pi", noise.R[rows] + L @ prior @ L.transpose(0, 2, 1)))
    assert np.allclose(emp, pred, rtol=0.05, atol=1e-6 * pred.max())


def test_rigorous_default_estimates_the_image_noise():
    """On a block formed from photos with 3 um image noise, the default run estimates the
    image-noise component near the simulated noise (other image errors add a little)."""
    from dataclasses import replace

    from postcal import simulation
    from postcal.io.block import block_from_table

    spec = simulation.SimSpec(seed=2)
    spec = replace(spec, flight=replace(spec.flight, strips=2, photos=10),
                   errors=replace(spec.errors, noise=3.0))
    sim = simulation.simulate(spec)
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec)).with_overrides(
        estimation={"snooping": False})
    block = block_from_table(sim.block, "simulated")
    result = postcal.solve(block, cfg, control=sim.control_points())
    vc = result.variance_components["block"]
    assert "image" in vc.estimated
    assert 0.002 < vc.image_sd_mm < 0.008
    assert result.block.global_test.applicable is False
    assert result.method == "rigorous"


def _one_photo_seed(seed: int) -> dict[str, tuple[float, float]]:
    from dataclasses import replace

    from postcal import simulation
    from postcal.io.block import block_from_table

    spec = simulation.SimSpec(seed=seed)
    spec = replace(spec, flight=replace(spec.flight, strips=3, photos=10),
                   errors=replace(spec.errors, noise=5.0))
    sim = simulation.simulate(spec)
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    res = postcal.solve(block_from_table(sim.block, "sim"), cfg, control=sim.control_points())
    truth = sim.truth["parameters"]
    return {p.name: (p.value - truth[p.name], p.sigma) for p in res.block.parameters
            if p.status.has_value and p.name in truth}


def test_reported_sd_agree_with_the_scatter_over_seeds():
    """The default run's sd (rigorous, image noise through the RO, components estimated with
    the exact covariance per model) against the scatter of its estimates over 10 seeded photo
    blocks: every orientation element and pa2 within a factor 2 (10 seeds leave about 25 % on
    the empirical sd), no bias.  (With the components estimated on the split covariance, phi1
    was reported 2x too pessimistic: planimetric and height components took up variance that
    was not there.)"""
    rows = [_one_photo_seed(s) for s in range(1, 11)]
    names = set.intersection(*(set(r) for r in rows))
    assert {"phi1", "kappa1", "phi2", "omega2", "kappa2", "pa2"} <= names
    for name in ("phi1", "kappa1", "phi2", "omega2", "kappa2", "pa2"):
        err = np.array([r[name][0] for r in rows])
        ratio = np.mean([r[name][1] for r in rows]) / err.std(ddof=1)
        assert 0.5 < ratio < 2.0, (name, ratio)
        assert abs(err.mean()) < 4 * err.std(ddof=1) / np.sqrt(len(rows)), name  # no bias


def test_components_are_not_inflated_by_the_x_parallax_field():
    """Noise-free photo block with an x-parallax field of 6-10 um: the deformation columns fit
    it, so the image component stays near its floor.  (A cut-off on the raw normal matrix of the
    deformation columns dropped the um columns against the rad ones: the field went into the
    image component, 4.3 um; the solver of postcal.adjustment.variance equilibrates the columns.)"""
    from dataclasses import replace

    from postcal import simulation
    from postcal.io.block import block_from_table

    spec = simulation.SimSpec(seed=1)
    spec = replace(spec, flight=replace(spec.flight, strips=2, photos=8),
                   errors=replace(spec.errors, noise=0.0),
                   formation=replace(spec.formation, ro_bias=(0.0,) * 5))
    sim = simulation.simulate(spec)
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec)).with_overrides(
        model={"sd_xy": 0.001, "sd_z": 0.001})
    result = postcal.solve(block_from_table(sim.block, "sim"), cfg, control=sim.control_points())
    assert result.variance_components["block"].image_sd_mm < 0.001  # mm: under 1 um
