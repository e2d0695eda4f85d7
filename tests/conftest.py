"""Shared fixtures: simulated blocks from the exact forward model (postcal.simulation.simulate_block)."""

from __future__ import annotations

import io

import numpy as np
import pytest

import postcal
from postcal.simulation import BlockSpec, simulate_block

# model.md section 5: phi1..kappa2 (rad), pa1 = pa3 = 8 um, pa2 = -5 um
TRUE = {"phi1": 3e-4, "kappa1": -2e-4, "phi2": 1.5e-4, "omega2": 2.5e-4, "kappa2": -1.8e-4,
        "pa1": 8.0, "pa2": -5.0, "pa3": 8.0}


def block_of(spec: BlockSpec):
    """Simulate, write to CSV text and read back: the path a user's file takes."""
    table, truth = simulate_block(spec)
    text = table.to_csv(index=False)
    return postcal.read_block(io.StringIO(text)), truth, text


def config_for(spec: BlockSpec, sd_xy: float | None = None, sd_z: float | None = None,
               **estimation) -> postcal.Config:
    """The configuration of a simulated block; ``sd_xy``, ``sd_z``: sd of one model coordinate
    (m), None: estimated."""
    return postcal.config_from_mapping({
        "camera": {"focal_length": spec.focal_length},
        "model": {"y_convention": spec.y_convention, "sd_xy": sd_xy, "sd_z": sd_z},
        "p_field": {"rows": spec.rows, "x_node": spec.x_node, "y_node": spec.y_node},
        "estimation": estimation,
    })


def named_truth(name: str, truth: dict[str, float]) -> float:
    """True value of a named parameter (tied names take the common value of their rows)."""
    if name in truth:
        return truth[name]
    kind, rows = name[:2], name[2:]
    vals = []
    for r in rows:
        pa, pb = truth.get(f"pa{r}", 0.0), truth.get(f"pb{r}", 0.0)
        vals.append({"pa": pa, "pb": pb, "pd": (pa + pb) / 2, "ps": (pa - pb) / 2}[kind])
    assert np.allclose(vals, vals[0]), f"{name}: rows differ in the truth"
    return vals[0]


@pytest.fixture
def strip_spec() -> BlockSpec:
    return BlockSpec(strips=1, photos=10, params=TRUE)


@pytest.fixture(scope="session")
def photo_sample():
    """samples/photo/sim.yaml simulated (seed 1, 4 strips of 16 photos, control on the
    perimeter): (sim, block, configuration).  Shared: do not modify."""
    from pathlib import Path

    from postcal import simulation
    from postcal.io.block import block_from_table
    from postcal.io.configfile import read_yaml

    root = Path(__file__).resolve().parents[1]
    spec = simulation.spec_from_mapping(read_yaml(root / "samples" / "photo" / "sim.yaml"))
    sim = simulation.simulate(spec)
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    return sim, block_from_table(sim.block, "sim"), cfg
