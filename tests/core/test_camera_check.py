"""A focal length the models cannot have is an error naming what they imply (issue 28, and
issue 29's R13: ``--focal-length 1520`` for the 152 mm photos of samples/photo/sim.yaml passed
with exit 0 and corrections written)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import postcal
from postcal import simulation
from postcal.cli import main
from postcal.config import PField
from postcal.core.geometry import LARGEST_FORMAT, OVERLAP, build_geometry, check_camera
from postcal.io.block import block_from_table
from postcal.io.configfile import read_yaml

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def sim():
    spec = simulation.spec_from_mapping(read_yaml(ROOT / "samples" / "photo" / "sim.yaml"))
    out = simulation.simulate(spec)
    return block_from_table(out.block.astype({c: str for c in ("strip", "model", "point")})
                            .astype({"x": float, "y": float, "z": float}), "sim/block.csv"), spec


def _ratio(block) -> float:
    """The median base-to-height ratio of the model points, computed here from the rows."""
    out = []
    for m in range(block.n_models):
        pc = block.xyz[[block.left_pc_row[m], block.right_pc_row[m]]]
        pts = block.xyz[(block.row_model == m) & (block.kind != 3)]
        b = np.linalg.norm(pc[1] - pc[0])
        out += list(b / (pc[0, 2] - pts[:, 2]))
    return float(np.median(out))


def test_the_right_focal_length_passes(sim):
    block, spec = sim
    f = spec.flight.focal_length
    check_camera(block, build_geometry(block, f, PField()), PField(x_node=92.0, y_node=86.25))
    check_camera(block, build_geometry(block, 0.9 * f, PField()), PField())  # 10 % off: a camera


@pytest.mark.parametrize("factor", [10.0, 0.1])
def test_a_focal_length_ten_times_off_names_the_one_implied(sim, factor):
    block, spec = sim
    f = factor * spec.flight.focal_length
    nodes = PField(x_node=92.0, y_node=86.25)  # as sim/postcal.yaml gives them
    implied = (1 - OVERLAP) * LARGEST_FORMAT / _ratio(block)
    assert implied == pytest.approx(spec.flight.focal_length, rel=0.05)
    with pytest.raises(postcal.InputError) as err:
        check_camera(block, build_geometry(block, f, PField()), nodes)
    text = str(err.value)
    assert f"the focal length {f:g} mm does not fit the models" in text
    assert f"implies f = {implied:.0f} mm" in text and "{focal_length}" not in text
    if factor > 1:
        assert "beyond any aerial photograph" in text
    else:  # 15.2 mm puts the points in a small photograph: the configured nodes say it is wrong
        assert "p_field.x_node is 92 mm" in text
        # without configured nodes nothing says it is wrong: small-format cameras exist
        check_camera(block, build_geometry(block, f, PField()), PField())


def test_the_command_line_refuses_it_with_exit_2(tmp_path):
    """R13: postcal simulate --config samples/photo/sim.yaml, then solve with --focal-length 1520."""
    runner = CliRunner()
    r = runner.invoke(main, ["-q", "simulate", "--config", str(ROOT / "samples" / "photo" / "sim.yaml"),
                             "--out", str(tmp_path / "sim")])
    assert r.exit_code == 0, r.output
    args = ["solve", str(tmp_path / "sim" / "block.csv"), "--config",
            str(tmp_path / "sim" / "postcal.yaml"), "-o", str(tmp_path / "c.csv")]
    r = runner.invoke(main, args + ["--focal-length", "1520"])
    assert r.exit_code == 2, r.output
    assert "the focal length 1520 mm does not fit the models" in r.stderr
    assert "implies f = 152 mm" in r.stderr and "--focal-length" in r.stderr
    assert not (tmp_path / "c.csv").exists()
