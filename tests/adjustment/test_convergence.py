"""Degenerate geometry and non-convergence (docs/method.md section 6.6): a
model whose points lie on a line is refused by id before adjusting; an adjustment that does not
converge is exit 1 naming the models, and nothing is written unless --write-unconverged; a free
datum's hinges are held, so that the free 2-strip block of the model-level simulator
converges."""

from __future__ import annotations

import csv
import io
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

import postcal
from postcal.adjustment.geometry_checks import degenerate_models
from postcal.adjustment.plain import adjust_block
from postcal.cli import main
from postcal.simulation import BlockSpec, simulate_block

from ..conftest import TRUE, config_for

SAMPLES = Path(__file__).resolve().parents[2] / "samples"

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "samples" / "block"

warnings.simplefilter("ignore", postcal.PostcalWarning)


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _on_a_line(table: pd.DataFrame, model: str) -> pd.DataFrame:
    """The points of ``model`` other than its projection centres moved onto the line through two
    of them: a model whose tie points lie on a line."""
    t = table.copy()
    rows = np.flatnonzero(((t["model"] == model) & (t["kind"] != "pc")).to_numpy())
    xyz = t.loc[rows, ["x", "y", "z"]].to_numpy(dtype=float)
    a, b = xyz[0], xyz[-1]
    d = (b - a) / np.linalg.norm(b - a)
    t.loc[rows, ["x", "y", "z"]] = a + ((xyz - a) @ d)[:, None] * d
    return t


@pytest.fixture
def work(tmp_path):
    shutil.copy(SAMPLE / "postcal.yaml", tmp_path / "postcal.yaml")
    table = pd.read_csv(SAMPLE / "block.csv", dtype={"x": float, "y": float, "z": float})
    table.to_csv(tmp_path / "block.csv", index=False)
    first = table.loc[table["strip"] == table["strip"].iloc[0], "model"].unique()
    middle = first[len(first) // 2]  # inside the first strip
    _on_a_line(table, middle).to_csv(tmp_path / "line.csv", index=False)
    return tmp_path, middle


@pytest.mark.parametrize("command", ["adjust", "solve"])
def test_a_model_on_a_line_is_refused_by_id_and_nothing_written(work, command):
    path, model = work
    r = run(command, path / "line.csv", "--config", path / "postcal.yaml", "-o", path / "o.csv")
    assert r.exit_code == 1, r.output
    assert "line.csv" in r.output and f"model {model}" in r.output and "on a line" in r.output
    assert "singular" in r.output
    assert not (path / "o.csv").exists()


def test_an_end_model_tied_by_one_line_and_a_centre_is_not_degenerate():
    """The models at the ends of a strip share one column of points and a projection centre
    with their neighbour: how strips are built, not a degenerate model."""
    table, _ = simulate_block(BlockSpec(strips=1, photos=10, params=TRUE))
    block = postcal.read_block(io.StringIO(table.to_csv(index=False)))
    assert degenerate_models(block) == []
    line = _on_a_line(table, str(block.model_ids[4]))
    found = degenerate_models(postcal.read_block(io.StringIO(line.to_csv(index=False))))
    assert [m for m, _ in found] == [4] and "on a line" in found[0][1]


def _one_iteration(path: Path) -> Path:
    cfg = path / "one.yaml"
    cfg.write_text((path / "postcal.yaml").read_text() + "adjustment: {max_iterations: 1}\n")
    return cfg


def test_adjust_that_does_not_converge_is_exit_1_and_writes_nothing(work):
    path, _ = work
    cfg = _one_iteration(path)
    r = run("adjust", path / "block.csv", "--config", cfg, "-o", path / "o.csv", "--report",
            path / "r.json")
    assert r.exit_code == 1, r.output
    assert "did not converge in 1 iteration;" in r.output and "largest residual RMS in model" in r.output
    assert "--write-unconverged" in r.output
    assert not (path / "o.csv").exists() and not (path / "r.json").exists()
    r = run("adjust", path / "block.csv", "--config", cfg, "-o", path / "o.csv", "--report",
            path / "r.json", "--write-unconverged")
    assert r.exit_code == 0, r.output
    assert (path / "o.csv").exists() and json.loads((path / "r.json").read_text())["converged"] is False
    assert "NOT converged" in r.output


def test_solve_that_does_not_converge_is_exit_1_and_writes_nothing(work):
    path, _ = work
    cfg = _one_iteration(path)
    r = run("solve", path / "block.csv", "--config", cfg, "-o", path / "o.csv", "--report",
            path / "r.json")
    assert r.exit_code == 1, r.output
    assert "did not converge in 1 iteration;" in r.output, r.output
    assert "largest residual RMS in models " in r.output, r.output  # three named, a plural
    assert not (path / "o.csv").exists() and not (path / "r.json").exists()
    r = run("solve", path / "block.csv", "--config", cfg, "-o", path / "o.csv", "--report",
            path / "r.json", "--write-unconverged")
    assert r.exit_code == 0, r.output
    report = json.loads((path / "r.json").read_text())
    assert report["unconverged"] and all("did not converge" in u for u in report["unconverged"])
    assert "[[Convergence]] NOT converged" in r.output
    # converged: the list is empty
    r = run("solve", path / "block.csv", "--config", path / "postcal.yaml", "--report",
            path / "r.json", "--force")
    assert r.exit_code == 0 and json.loads((path / "r.json").read_text())["unconverged"] == []


def test_batch_writes_an_error_row_for_a_block_that_does_not_converge(work, tmp_path):
    path, _ = work
    blocks = tmp_path / "blocks"
    for name, cfg in (("good", path / "postcal.yaml"), ("stuck", _one_iteration(path))):
        (blocks / name).mkdir(parents=True)
        shutil.copy(path / "block.csv", blocks / name / "block.csv")
        shutil.copy(cfg, blocks / name / "postcal.yaml")
    r = run("batch", blocks / "good", blocks / "stuck", "--out", tmp_path / "out")
    table = pd.read_csv(tmp_path / "out" / "summary.csv")
    status = dict(zip(table["block"], table["status"]))
    assert status == {"good": "ok", "stuck": "failed"}, r.output
    message = table.loc[table["block"] == "stuck", "message"].iloc[0]
    assert "did not converge" in message
    assert not (tmp_path / "out" / "stuck" / "corrected.csv").exists()


def test_the_free_datum_of_a_hinged_two_strip_block_converges():
    """Two strips of the model-level simulator (flat terrain) share one line of points: the
    second strip can turn about it.  The free datum holds that turn at the block's own
    coordinates: converged in a few iterations (was: 20 iterations, steps of 30-80 m, not
    converged), and the residuals are those of the strips themselves."""
    spec = BlockSpec(strips=2, photos=30, model_noise=(0.01, 0.025), seed=1)
    table, _ = simulate_block(spec)
    block = postcal.read_block(io.StringIO(table.to_csv(index=False)))
    cfg = config_for(spec, sd_xy=0.01, sd_z=0.025)
    result = adjust_block(block, None, cfg)
    assert result.datum == "free" and result.converged and result.iterations <= 4
    assert 0.7 < result.sigma0 < 1.3
    # the second strip is not turned (it was by 0.036 rad: 65 m at its far edge): the points
    # stay within the models' own errors of the block file
    moved = np.abs(result.transformed - block.xyz).max()
    assert moved < 2.0


def test_not_converged_names_the_setting_in_the_library_and_the_flag_on_the_command_line(work):
    """The library's error names its argument (``unconverged``); the command line's names the
    flag (postcal.cli.wording)."""
    from postcal.cli.wording import FLAGS

    path, _ = work
    block = postcal.read_block(path / "block.csv")
    cfg = postcal.read_config(_one_iteration(path))
    for call in (lambda: adjust_block(block, None, cfg),
                 lambda: postcal.solve(block, cfg, method="rigorous")):
        with pytest.raises(postcal.ComputationError) as err:
            call()
        text = str(err.value)
        assert "did not converge" in text and "unconverged=True" in text and "--" not in text
        assert err.value.worded(FLAGS).endswith("write it anyway with --write-unconverged")


def _in_plan(table: pd.DataFrame, model: str, keep: float) -> pd.DataFrame:
    """The points of ``model`` other than its projection centres moved towards one line in plan:
    their offsets across it scaled by ``keep`` (0: on the line in plan, in a vertical plane with
    the terrain relief; heights unchanged)."""
    t = table.copy()
    rows = np.flatnonzero(((t["model"] == model) & (t["kind"] != "pc")).to_numpy())
    xy = t.loc[rows, ["x", "y"]].to_numpy(dtype=float)
    c = xy.mean(axis=0)
    _, _, vt = np.linalg.svd(xy - c)
    a = (xy - c) @ vt.T
    a[:, 1] *= keep
    t.loc[rows, ["x", "y"]] = c + a @ vt
    return t


@pytest.fixture(scope="module")
def sim_table():
    """The block of samples/photo/sim.yaml (4 strips of 15 models, 6 tie points each, 30 m
    relief), as postcal simulate writes it."""
    from postcal import simulation
    from postcal.io.configfile import read_yaml

    spec = simulation.spec_from_mapping(read_yaml(ROOT / "samples" / "photo" / "sim.yaml"))
    sim = simulation.simulate(spec)
    return sim.block.astype({"x": float, "y": float, "z": float}), spec


def test_tie_points_on_a_line_in_plan_are_refused_naming_the_model(sim_table):
    """The issue's model: its tie points moved onto one line (its projection centres off it);
    in space they still span the relief (s2/s1 0.01), so the check in space let it through and
    the free adjustment stopped naming other models.  In plan they lie on a line: refused
    before adjusting, by id."""
    table, spec = sim_table
    bad = "S1M0005"
    block = postcal.read_block(io.StringIO(_in_plan(table, bad, 0.0).to_csv(index=False)))
    cfg = postcal.config_from_mapping({"camera": {"focal_length": 152.0}})
    with pytest.raises(postcal.ComputationError, match=f"model {bad}: its points other than the "
                       "projection centres lie on one line in plan"):
        adjust_block(block, None, cfg)


def test_a_non_converged_adjustment_names_the_weakest_model(sim_table):
    """The same model's tie points 2 % of their width off one line in plan (not degenerate):
    the free adjustment does not converge, and the message names it as the weakest geometry
    besides the models with the largest residuals."""
    table, _ = sim_table
    bad = "S1M0005"
    block = postcal.read_block(io.StringIO(_in_plan(table, bad, 0.02).to_csv(index=False)))
    assert degenerate_models(block) == []
    cfg = postcal.config_from_mapping({"camera": {"focal_length": 152.0}})
    with pytest.raises(postcal.ComputationError) as err:
        adjust_block(block, None, cfg)
    text = str(err.value)
    assert f"the weakest geometry: {bad} (its points other than the projection centres" in text
    # and only it: every other model spans its points
    assert text.count("within s2/s1") == 1


@pytest.mark.parametrize("command", ["solve", "adjust"])
def test_a_model_held_only_by_points_on_a_line_is_named_by_id(tmp_path, command):
    """samples/strip with model S1M03's tie points but those on its base line removed: the
    singular model system names S1M03 (it said "local model number 2")."""
    rows = list(csv.reader(io.StringIO((SAMPLES / "strip" / "block.csv").read_text())))
    keep = [r for r in rows[1:] if not (r[1] == "S1M03" and r[3] != "pc"
                                        and not r[2].endswith("+00"))]
    with (tmp_path / "b.csv").open("w", newline="") as f:
        csv.writer(f).writerows([rows[0], *keep])
    r = run(command, tmp_path / "b.csv", "--config", SAMPLES / "strip" / "postcal.yaml")
    assert r.exit_code == 1, r.output
    # solve refuses it before adjusting (its orientation errors: two points besides the
    # centres); adjust (a similarity per model) finds it singular
    said = ("model S1M03: 2 points besides its projection centres" if command == "solve"
            else "model S1M03: check its tie points")
    assert said in r.output, r.output
    assert "local model" not in r.output


def test_a_model_with_two_points_besides_its_centres_is_refused_by_the_rigorous_solve(tmp_path):
    """samples/block with model S2M05 left with two tie points (and its two projection
    centres): the rigorous solve refuses it by id before adjusting (its strips' adjustment
    turned the strip about z and named three healthy end models after 20 iterations, with or
    without the image noise); the plain adjustment still converges."""
    text = (SAMPLES / "block" / "block.csv").read_text().splitlines()
    drop = ("S2M05,T006_+01,", "S2M05,T006_+03,", "S2M05,T007_+01,", "S2M05,T007_+03,")
    kept = [ln for ln in text if not any(d in ln for d in drop)]
    assert len(kept) == len(text) - 4
    (tmp_path / "b.csv").write_text("\n".join(kept) + "\n")
    cfg = SAMPLES / "block" / "postcal.yaml"
    r = run("solve", tmp_path / "b.csv", "--config", cfg)
    assert r.exit_code == 1, r.output
    assert "model S2M05: 2 points besides its projection centres" in r.output, r.output
    r = run("adjust", tmp_path / "b.csv", "--config", cfg)
    assert r.exit_code == 0, r.output
