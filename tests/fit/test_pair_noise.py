"""Image noise in the pair tests of the direct method: each tie pair whitened with its
3 x 3 covariance (model sd plus the image noise of its two model points through the relative
orientation and the intersection), three variance components estimated inside the snooping."""

from __future__ import annotations

import io
import warnings
from dataclasses import replace

import numpy as np
import pytest

import postcal
from postcal import simulation
from postcal.core.design import tie_pairs
from postcal.core.geometry import build_geometry
from postcal.core.parameters import Parameterisation, base_names
from postcal.fit.fitter import tie_rows
from postcal.io.block import block_from_table
from postcal.simulation import BlockSpec, simulate_block
from postcal.stats.components import estimate_components, estimate_pair_components
from postcal.stats.whitening import pair_whitening

from ..conftest import config_for


def _photo_block(seed: int, noise: float, systematic: bool = False, strips: int = 4,
                 photos: int = 16):
    spec = simulation.SimSpec(seed=seed)
    spec = replace(spec, flight=replace(spec.flight, strips=strips, photos=photos),
                   errors=replace(spec.errors, noise=noise))
    sim = simulation.simulate(spec if systematic else spec.without_systematic_errors())
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    return sim.block.copy(), cfg


def _solve(table, cfg):
    block = block_from_table(table, "sim")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return postcal.solve(block, cfg, method="direct"), block


# --- the estimator against an independent computation ------------------------------------------

def _synthetic(g: int, s_true: np.ndarray, seed: int):
    """g pairs with random 3 x 3 image blocks, rows a random design of 7 parameters."""
    rng = np.random.default_rng(seed)
    V = np.zeros((3, g, 3, 3))
    V[0, :, 0, 0] = V[0, :, 1, 1] = 1.0
    V[1, :, 2, 2] = 1.0
    B = rng.normal(size=(g, 3, 3)) * rng.uniform(0.2, 2.0, size=(g, 1, 1))
    V[2] = B @ B.transpose(0, 2, 1)
    rows = 1
    param = Parameterisation.of(base_names(rows)[:7], rows)
    K = param.T.shape[0]
    A = np.zeros((3 * g, K))
    A[:, :7] = rng.normal(size=(3 * g, 7))
    _, chol = pair_whitening(V, s_true)
    e = (chol @ rng.normal(size=(g, 3, 1)))[:, :, 0].reshape(-1)
    return A, A[:, :7] @ rng.normal(size=7) + e, V, param


def test_pair_components_recover_three_simulated_components():
    """Known factors (xy 0.5, z 2, image 1.5) on 4,000 synthetic pairs: each within 3 of its
    reported sd, and the reported sd within 30 % of the scatter over 12 seeds."""
    s_true = np.array([0.5, 2.0, 1.5])
    got, sds = [], []
    for seed in range(12):
        A, l, V, param = _synthetic(4000, s_true, seed)
        pc = estimate_pair_components(A, l, V, param, 152.0, 1e-6, np.ones(3, dtype=bool),
                                      np.full(3, 1e-6))
        assert pc.free.all()
        assert (np.abs(pc.variance - s_true) < 3 * pc.variance_sd).all(), (seed, pc.variance)
        got.append(pc.variance)
        sds.append(pc.variance_sd)
    ratio = np.mean(sds, axis=0) / np.std(got, axis=0, ddof=1)
    assert (0.7 < ratio).all() and (ratio < 1.3).all(), ratio


def test_pair_components_reduce_to_the_diagonal_estimator():
    """Without an image component (held at 0) the 3 x 3 estimator is the per-row one of the
    DX/DY and DZ groups (estimate_components, Foerstner's iteration)."""
    rng = np.random.default_rng(3)
    g = 1500
    A = rng.normal(size=(3 * g, 7))
    sd = np.tile([0.7, 0.7, 1.6], g)
    l = rng.normal(size=3 * g) * sd
    param = Parameterisation.of(base_names(1)[:7], 1)
    Aw = np.zeros((3 * g, param.T.shape[0]))
    Aw[:, :7] = A
    V = np.zeros((3, g, 3, 3))
    V[0, :, 0, 0] = V[0, :, 1, 1] = 1.0
    V[1, :, 2, 2] = 1.0
    pc = estimate_pair_components(Aw, l, V, param, 152.0, 1e-6, np.array([True, True, False]),
                                  np.zeros(3), start=np.array([1.0, 1.0, 0.0]), rtol=1e-8)
    vc = estimate_components(Aw, l, param, 152.0, 1e-6, np.tile([0, 0, 1], g), 2, rtol=1e-10)
    assert np.allclose(pc.variance[:2], vc.variance, rtol=1e-5)
    # the sd of a variance factor, s^2 sqrt(2 / r), to the neglect of the hat blocks
    assert np.allclose(pc.variance_sd[:2], vc.variance_sd, rtol=0.02)


# --- when the image noise is modelled ------------------------------------------------------------

def test_model_noise_blocks_keep_the_sd_whitening():
    """A block formed without photos (model noise alone, image_sd left null): the image
    component is not significant on the screening sub-block, the pairs keep the sd whitening;
    image_sd 0 never models it; image_sd given always does."""
    spec = BlockSpec(strips=3, photos=20, model_noise=(0.02, 0.05), seed=2)
    table, _ = simulate_block(spec)
    block = postcal.read_block(io.StringIO(table.to_csv(index=False)))
    cfg = config_for(spec)
    geom = build_geometry(block, cfg.camera.focal_length, cfg.p_field)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert tie_rows(block, geom, cfg)[0].image is None
        off = cfg.with_overrides(camera={"image_sd": 0.0})
        assert tie_rows(block, build_geometry(block, off.camera.focal_length, off.p_field), off)[0].image is None
        on = cfg.with_overrides(camera={"image_sd": 0.004})
        rows = tie_rows(block, build_geometry(block, on.camera.focal_length, on.p_field), on)[0]
    assert rows.image is not None and not rows.image.estimated


def test_photo_block_pairs_carry_the_image_noise():
    """On a block formed from photos the pair covariance predicts the scatter of the
    discrepancies after the block adjustment: per axis within 25 % (the marginal covariance of
    the model points, without taking out what each model's similarity absorbs, predicts 3-5x
    the sd)."""
    table, cfg = _photo_block(1, 5.0)
    cfg = cfg.with_overrides(camera={"image_sd": 0.005})
    block = block_from_table(table, "sim")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = tie_rows(block, build_geometry(block, cfg.camera.focal_length, cfg.p_field), cfg)[0]
    assert rows.image is not None
    G = rows.image.G * rows.sd[:, None] * rows.sd[None, :]
    pred = np.sqrt(np.array([G[:, i, i].mean() for i in range(3)]))
    emp = np.sqrt((rows.D ** 2).mean(axis=0))
    assert (np.abs(emp / pred - 1) < 0.25).all(), (emp, pred)


# --- the direct method on photo blocks, no sd given ------------------------------------------------

SEEDS = (1, 2, 3, 4, 5, 6)


@pytest.mark.parametrize("noise", [3.0, 5.0])
def test_direct_estimates_the_image_sd_on_photo_blocks(noise):
    """4 strips x 16 photos, no systematic errors, image noise alone, no sd given: the image
    sd within 20 % of the simulated value on every seed and within 10 % on their mean; the
    planimetric component held at its floor on every seed.  (Measured: 0.83-1.13 of the truth;
    within 3 of its sd on about half the seeds: the pair covariance is an approximation of the
    adjusted discrepancies', and on most seeds the height component takes 3-6 cm per 5 um;
    see test_direct_image_sd_within_three_sd.)"""
    est = []
    for seed in SEEDS:
        res, _ = _solve(*_photo_block(seed, noise))
        vc = res.variance_components["block"]
        assert vc.image_sd_mm is not None and "image" not in vc.held
        assert abs(vc.image_sd_mm / (noise / 1000) - 1) < 0.2, (seed, vc.image_sd_mm)
        assert "xy" in vc.held, (seed, vc.sd_xy_m)
        est.append(vc.image_sd_mm)
    assert abs(np.mean(est) / (noise / 1000) - 1) < 0.1, est


@pytest.mark.xfail(strict=True, reason="the direct pair covariance approximates the adjusted "
                   "discrepancies: on about half the seeds the image sd is 3-5 of its sd off "
                   "and the height component is not held")
def test_direct_image_sd_within_three_sd():
    for seed in SEEDS:
        res, _ = _solve(*_photo_block(seed, 5.0))
        vc = res.variance_components["block"]
        assert abs(vc.image_sd_mm - 0.005) < 3 * vc.image_sd_mm_sd, seed
        assert {"xy", "z"} <= set(vc.held), seed


def test_few_good_pairs_flagged_on_photo_blocks():
    """Blunder-free photo blocks (3 and 5 um, with and without the systematic errors), no sd
    given: at most 0.5 % of the tie pairs flagged."""
    flagged = total = 0
    for seed in SEEDS[:4]:
        for noise, systematic in ((3.0, False), (5.0, True)):
            table, cfg = _photo_block(seed, noise, systematic)
            res, block = _solve(table, cfg)
            flagged += len(res.blunders)
            total += tie_pairs(block).size
    assert flagged <= 0.005 * total, (flagged, total)


def test_blunders_found_on_photo_blocks():
    """1 % of the tie points of a photo block (5 um, systematic errors) get a gross error of 10
    to 50 discrepancy sd in one coordinate of one model: all of them found, few good pairs
    flagged, the image component still estimated."""
    table, cfg = _photo_block(7, 5.0, True)
    rng = np.random.default_rng(5)
    tie = np.flatnonzero((table["kind"] == "tie").to_numpy())
    paired = table.iloc[tie].groupby(["strip", "point"])["model"].transform("size").to_numpy() > 1
    points = np.unique(table["point"].to_numpy()[tie[paired]])
    chosen = rng.choice(points, size=max(3, int(0.01 * points.size)), replace=False)
    pt = table["point"].to_numpy()
    hit = np.array([rng.choice(tie[paired][pt[tie[paired]] == p]) for p in chosen])
    axis = rng.integers(0, 3, size=hit.size)
    sigma = np.array([0.08, 0.12, 0.2])[axis]  # about the sd of a discrepancy at 5 um
    size = rng.uniform(10, 50, size=hit.size) * sigma * rng.choice([-1, 1], size=hit.size)
    for r, a, s in zip(hit, axis, size):
        table.iloc[r, table.columns.get_loc("xyz"[a])] += s
    res, block = _solve(table, cfg)
    found = {b.point for b in res.blunders}
    assert set(chosen) <= found, set(chosen) - found
    assert len(found - set(chosen)) <= 0.005 * tie_pairs(block).size + 1
    vc = res.variance_components["block"]
    assert vc.image_sd_mm is not None and abs(vc.image_sd_mm / 0.005 - 1) < 0.3


def test_direct_report_gives_the_image_component_and_matches_the_schema():
    """report.json of a direct run that carries the image noise: the image sd with its sd per
    solution, the pooled one for the congruency tests, valid against report.schema.json."""
    import json

    from jsonschema import Draft202012Validator

    from ..report.test_schema import _schema, assert_valid

    res, _ = _solve(*_photo_block(2, 5.0))
    report = json.loads(json.dumps(res.to_dict(), allow_nan=False))
    vc = report["variance_components"]
    assert vc["block"]["image_sd_mm"] > 0 and vc["block"]["image_sd_mm_sd"] > 0
    assert "image" in vc["block"]["estimated"] and "image" in vc["block"]["redundancy"]
    assert vc["congruency"]["image_sd_mm"] > 0
    assert_valid(Draft202012Validator(_schema("report")), report)
