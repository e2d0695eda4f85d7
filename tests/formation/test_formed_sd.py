"""The reported sd of the rigorous solve on blocks formed from one measurement per photo and
point (postcal form) against the scatter of its estimates over seeds: with the photo-level image
noise (postcal.adjustment.photo_noise) they agree; with the noise of every model taken as its own (the
block without form's record) the sd of phi1 is many times its scatter."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

import postcal
from postcal import simulation
from postcal.core.block import IMAGE_SD_COLUMN as RECORD
from postcal.formation import form, inputs
from postcal.formation.camera import InteriorOrientation
from postcal.io.block import block_from_table

warnings.simplefilter("ignore", postcal.PostcalWarning)
pytestmark = pytest.mark.filterwarnings("ignore::postcal.PostcalWarning")
F = 152.0
SD = 0.003  # mm
SEEDS = range(1, 7)


def _spec(seed: int) -> simulation.SimSpec:
    spec = simulation.SimSpec(seed=seed)
    spec = replace(spec, flight=replace(spec.flight, strips=3, photos=6))
    return replace(spec.without_systematic_errors(), errors=replace(spec.errors, noise=3.0))


def _formed(seed: int):
    """Block formed from the noisy photos of seed ``seed`` (its own flight and terrain), and its
    control; the truth of every parameter is 0 (no systematic errors)."""
    spec = _spec(seed)
    sim = simulation.simulate(spec)
    lay = simulation.photo_layout(spec, np.random.default_rng(spec.seed))
    ip, jp, xy = simulation.photo_measurements(spec, lay)
    xy = xy + np.random.default_rng(seed + 100).normal(0, SD, xy.shape)
    meas = inputs.Measurements("m", np.array(lay.photo_ids, dtype=object)[ip],
                             np.array(lay.point_ids, dtype=object)[jp], xy,
                             np.full(ip.size, SD), np.arange(ip.size) + 2)
    flight = simulation.flight_of(lay)
    kinds = {p: ("check" if r == "check" else "control") for p, r in zip(lay.point_ids, lay.role)
             if r != "tie"}
    result = form.form_block(meas, InteriorOrientation("c", F), flight, form.FormSettings(snooping=False),
                             (kinds, {}))
    table = result.block.astype({"x": float, "y": float, "z": float})
    table[RECORD] = table[RECORD].map(lambda v: f"{v:g}")
    return spec, block_from_table(table, "formed"), sim.control_points()


@pytest.fixture(scope="module")
def runs():
    """Per seed the estimates and reported sd of the photo-level solve; for the first seed also
    those of the same block without form's record (one measurement per model assumed)."""
    photo: list[dict[str, tuple[float, float]]] = []
    model: dict[str, tuple[float, float]] = {}
    for seed in SEEDS:
        spec, block, control = _formed(seed)
        cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec)).with_overrides(
            camera={"image_sd": SD}, model={"sd_xy": 0.002, "sd_z": 0.002},
            estimation={"snooping": False})
        blocks = [block] if model else [block, replace(block, table=block.table.drop(columns=RECORD))]
        for i, b in enumerate(blocks):
            r = postcal.solve(b, cfg, control=control)
            est = {p.name: (p.value, p.sigma) for p in r.block.parameters if p.status.is_unknown}
            if i == 0:
                photo.append(est)
            else:
                model = est
    return photo, model


def _ratios(rows: list[dict[str, tuple[float, float]]]) -> dict[str, float]:
    """Reported sd (RMS over the seeds) over the RMS error (truth 0) of every parameter."""
    names = set.intersection(*(set(r) for r in rows))
    return {n: float(np.sqrt(np.mean([r[n][1] ** 2 for r in rows]))
                     / np.sqrt(np.mean([r[n][0] ** 2 for r in rows]))) for n in sorted(names)}


def test_the_photo_level_sd_matches_the_scatter(runs):
    photo, _ = runs
    ratios = _ratios(photo)
    assert {"phi1", "kappa1", "phi2", "omega2", "kappa2"} <= set(ratios), ratios
    # 6 seeds: the RMS error of an honest sd lies within 0.64-2.2 of it (95 %, chi-square with
    # 6 degrees of freedom); measured 0.6-2.3 (phi1 1.3)
    assert all(0.4 < v < 2.5 for v in ratios.values()), ratios
    assert 0.6 < ratios["phi1"] < 2.0, ratios


def test_the_model_level_sd_of_phi1_is_many_times_the_scatter(runs):
    photo, model = runs
    rms = np.sqrt(np.mean([r["phi1"][0] ** 2 for r in photo]))
    # the image noise of every model taken as its own: the sd of phi1 (about 1e-5 rad) is 20
    # times the scatter of the estimates
    assert model["phi1"][1] > 5 * rms, (model["phi1"], rms)
    assert photo[0]["phi1"][1] < model["phi1"][1] / 4, (photo[0]["phi1"], model["phi1"])
