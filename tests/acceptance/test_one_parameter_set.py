"""One parameter set per geometry and control, on blocks formed by ``postcal form`` from a COLMAP
text model (bench/trust_formed.py: 3 strips x 10 photos, one measurement per photo and point,
3 um image noise, the x-parallax field of samples/photo/sim.yaml, control on the perimeter):
every seed, with the photo-level image noise (form's ``image_sd`` column) and without it, gives
the parameter set of the noise-free block; with the photo-level model the reported sd agree
with the scatter of the estimates and the estimates are unbiased.

(On f4d1806 the set was decided on the data-weighted normal equations: seed 1 lost pb13 with
the photo-level model, the block without the column kept it.)"""

from __future__ import annotations

import sys
import tempfile
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import trust_formed as tf  # noqa: E402

import postcal  # noqa: E402
from postcal import simulation  # noqa: E402
from postcal.core.block import IMAGE_SD_COLUMN  # noqa: E402

SEEDS = range(1, 9)


def _run(seed: int, noise: float = 3.0) -> dict[str, dict[str, tuple[float, float, float | None]]]:
    """Per stochastic model ("photo": the block as formed, "model": without its image_sd
    column) the estimated parameters: value, sd and truth (None without one)."""
    spec = tf.spec_for(seed, 3, 10, noise)
    sim = simulation.simulate(spec)
    lay, table, ip, jp, meas, random = tf.measurements(spec, seed + 100)
    truth = dict(sim.truth["parameters"])
    truth.update(tf.ro_truth(spec, lay, ip, jp, meas, random))
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    with tempfile.TemporaryDirectory() as d:
        block, control = tf.formed_block(Path(d), spec, lay, table, sim.control, None)
    out = {}
    plain = replace(block, table=block.table.drop_columns([IMAGE_SD_COLUMN]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for label, b in (("photo", block), ("model", plain)):
            r = postcal.solve(b, cfg, control=control)
            out[label] = {p.name: (p.value, p.sigma, tf.true_value(p.name, truth))
                          for p in r.block.parameters if p.status.is_unknown}
    return out


@pytest.fixture(scope="module")
def runs():
    return [_run(seed) for seed in SEEDS], _run(1, noise=0.0)


def test_every_seed_and_stochastic_model_has_the_noise_free_parameter_set(runs):
    noisy, clean = runs
    want = tuple(clean["photo"])
    assert {"phi1", "kappa1", "phi2", "omega2", "kappa2", "pa2"} <= set(want), want
    assert tuple(clean["model"]) == want
    for seed, r in zip(SEEDS, noisy):
        for label in ("photo", "model"):
            assert tuple(r[label]) == want, (seed, label, tuple(r[label]), want)


def test_the_photo_level_sd_match_the_scatter_and_the_estimates_are_unbiased(runs):
    noisy, _ = runs
    n = len(noisy)
    ratios, biases = {}, {}
    for name in noisy[0]["photo"]:
        value, sd, true = (np.array([r["photo"][name][i] for r in noisy]) for i in range(3))
        assert true[0] is not None, name
        err = value - true.astype(float)
        scatter = err.std(ddof=1)
        ratios[name] = float(sd.mean() / scatter)
        biases[name] = float(abs(err.mean()) / (scatter / np.sqrt(n)))
    # measured 0.71-1.06 and at most 1.4 standard errors (8 seeds)
    assert all(0.7 <= v <= 1.4 for v in ratios.values()), ratios
    assert all(v <= 4 for v in biases.values()), biases
