"""A strip left out of the block-wide solution (not congruent with the rest) keeps its rows in
the rigorous adjustment that ties its neighbours, deformed by parameters of its own (eliminated
as nuisance): held undeformed it acted as an undeformed reference, and the block-wide parameter
set changed with the outcome of the congruency test, that is with the noise.

The case (a review of 2026-12-25): samples/photo/sim.yaml, seed 1, free datum.  S1 is rejected;
the block-wide solution had rank 7 and printed phi2 = 18.5 +- 3.2 mgon as "estimated" against a
true 9.6 (it estimates phi2 + 0.57 mgon/um x (pa1 + pa3) = 27.8 on the other three strips)."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

import postcal
from postcal.io.block import block_from_table

warnings.simplefilter("ignore", postcal.PostcalWarning)


@pytest.fixture(scope="module")
def solved(photo_sample):
    sim, block, cfg = photo_sample
    res = postcal.solve(block, cfg)  # free datum: no control
    table = sim.block
    rest = block_from_table(table[table["strip"].astype(str) != "S1"].reset_index(drop=True),
                            "sim without S1")
    alone = postcal.solve(rest, replace(cfg, estimation=replace(cfg.estimation,
                                                                 block_from="all")))
    return res, alone


def _unknowns(res):
    return {p.name: p for p in res.block.parameters if p.status.is_unknown}


def test_the_rejected_strip_adds_no_block_wide_parameter(solved):
    res, alone = solved
    assert res.congruency is not None and "S1" not in res.congruency.used  # the case
    mine, theirs = _unknowns(res), _unknowns(alone)
    assert set(mine) == set(theirs), (sorted(mine), sorted(theirs))
    assert {n: p.status for n, p in mine.items()} == {n: p.status for n, p in theirs.items()}
    assert mine["phi2"].status == "combined"


def test_the_estimates_are_those_of_the_congruent_strips(solved):
    """S1's rows still tie S2 to the rest through its similarities, so the estimates are not
    identical to those of S2-S4 alone, but each within a third of its sd of them."""
    res, alone = solved
    mine, theirs = _unknowns(res), _unknowns(alone)
    for n, p in mine.items():
        assert abs(p.value - theirs[n].value) < np.hypot(p.sigma, theirs[n].sigma) / 3, \
            (n, p.value, theirs[n].value, p.sigma)
