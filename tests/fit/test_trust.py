"""Acceptance of the direct method on blunder-free blocks, at a reduced size (the full sizes,
60 x 50 and 1000 strips, are in bench/trust_direct.py): with no sd given the variance components
are estimated before and during the snooping, the pairs flagged stay at the snooping level, the
strips rejected at the stated error rate, and the global test is not applicable (never failed)."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from trust_direct import block_and_config, figures  # noqa: E402

import postcal  # noqa: E402

NOISE = (0.01, 0.025)  # the simulated sd of one model coordinate, m


@pytest.fixture(scope="module")
def clean():
    block, cfg = block_and_config(25, 30, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return postcal.solve(block, cfg, method="direct")


def test_clean_block_flags_at_most_the_snooping_level(clean):
    fig = figures(clean)
    assert fig["pairs"] > 2000
    # snooping_alpha = 0.001 per pair: about 0.1 % false alarms; 0.3 % is the acceptance bound
    # (before the components were estimated during the snooping: 0.8 %)
    assert fig["flagged_share"] <= 0.003, fig
    assert fig["strips_rejected"] <= 1
    assert fig["global_test"] == "not applicable"


def test_clean_block_components_recover_the_noise(clean):
    vc = clean.variance_components["block"]
    for key, true in (("xy", NOISE[0]), ("z", NOISE[1])):
        est, sd = getattr(vc, f"sd_{key}_m"), getattr(vc, f"sd_{key}_m_sd")
        assert 0 < sd < 0.05 * true
        assert abs(est - true) < 4 * sd, (key, est, sd)
    g = clean.block.global_test
    assert g.applicable is False and g.passed is None
    assert not any("global test" in w for w in clean.warnings)


def test_blundered_block_without_sd_finds_the_blunders_and_the_noise():
    """Gross errors and no sd given: the components are estimated before the first test and
    again after the rejections, so the blunders neither hide in inflated components nor leave
    them inflated."""
    from ..conftest import config_for
    from .test_blunders import SD, SPEC, _blundered

    block, truth, bad, n_tie = _blundered()
    cfg = config_for(SPEC)  # sd_xy, sd_z null: estimated
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = postcal.solve(block, cfg, method="direct")
    found = {b.point for b in result.blunders}
    assert bad <= found, f"missed {bad - found}"
    assert len(found - bad) <= 0.005 * n_tie
    vc = result.variance_components["block"]
    for key, true in (("xy", SD[0]), ("z", SD[1])):
        assert abs(getattr(vc, f"sd_{key}_m") - true) < 4 * getattr(vc, f"sd_{key}_m_sd"), (key, vc)
    assert result.block.global_test.applicable is False
