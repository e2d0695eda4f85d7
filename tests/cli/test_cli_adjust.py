"""postcal simulate, postcal adjust and solve --method rigorous through the command line."""

from __future__ import annotations

import json

import pandas as pd
import pytest
import yaml
from click.testing import CliRunner

from postcal.cli import main


def run(*args, input=None):
    return CliRunner().invoke(main, [str(a) for a in args], input=input)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    (out / "sim.in.yaml").write_text(yaml.safe_dump({"flight": {"strips": 2, "photos": 8},
                                                     "seed": 3}))
    r = run("simulate", "--config", out / "sim.in.yaml", "--out", out)
    assert r.exit_code == 0, r.output
    return out


def test_simulate_writes_everything(sim):
    for name in ("block.csv", "control.csv", "truth.json", "sim.yaml", "postcal.yaml"):
        assert (sim / name).is_file()
    used = yaml.safe_load((sim / "sim.yaml").read_text())
    assert used["flight"]["strips"] == 2 and used["seed"] == 3
    truth = json.loads((sim / "truth.json").read_text())
    assert {"parameters", "points", "ro_errors_systematic", "spec"} <= set(truth)
    r = run("simulate", "--config", sim / "sim.in.yaml", "--out", sim)
    assert r.exit_code == 2 and "exists already" in r.output and "--force" in r.output


def test_adjust_outputs(sim, tmp_path):
    out, pts, rep = tmp_path / "adj.csv", tmp_path / "points.csv", tmp_path / "adj.json"
    r = run("adjust", sim / "block.csv", "--control", sim / "control.csv", "--config",
            sim / "postcal.yaml", "-o", out, "--points", pts, "--report", rep)
    assert r.exit_code == 0, r.output
    assert "check-point RMSE" in r.output and "datum: control" in r.output
    src, adj = pd.read_csv(sim / "block.csv"), pd.read_csv(out)
    assert list(adj.columns) == list(src.columns) + ["vx", "vy", "vz"]
    assert len(adj) == len(src)
    # the block is already adjusted: adjusting again changes nothing
    assert (adj[["x", "y", "z"]] - src[["x", "y", "z"]]).abs().max().max() < 1e-4
    report = json.loads(rep.read_text())
    assert report["datum"] == "control" and report["check_points"]["count"] > 0
    points = pd.read_csv(pts)
    assert set(points.columns) == {"point", "kind", "models", "x", "y", "z"}
    # the output is valid input
    r = run("solve", out, "--method", "direct", "--config", sim / "postcal.yaml")
    assert r.exit_code == 0, r.output


def test_adjust_without_control_is_free(sim):
    r = run("adjust", sim / "block.csv")
    assert r.exit_code == 0, r.output
    assert "datum: free" in r.output


def test_solve_rigorous(sim, tmp_path):
    rep, pts = tmp_path / "r.json", tmp_path / "points.csv"
    r = run("solve", sim / "block.csv", "--config", sim / "postcal.yaml", "--method", "rigorous",
            "--control", sim / "control.csv", "--report", rep, "--points", pts)
    assert r.exit_code == 0, r.output
    points = pd.read_csv(pts)
    truth = json.loads((sim / "truth.json").read_text())["points"]
    ties = points[points["point"].isin(truth)]
    err = ties[["x", "y", "z"]].to_numpy() - [truth[p] for p in ties["point"]]
    assert len(ties) > 20 and abs(err).max() < 1.0  # adjusted points near the truth (m)
    assert "rigorous method" in r.output and "check-point RMSE (mm) z" in r.output
    report = json.loads(rep.read_text())
    assert report["check_points"]["rmse_after"]["z"] < report["check_points"]["rmse_before"]["z"]


def test_points_need_rigorous(sim, tmp_path):
    r = run("solve", sim / "block.csv", "--method", "direct", "--config", sim / "postcal.yaml", "--points",
            tmp_path / "p.csv")
    assert r.exit_code == 2 and "--method rigorous" in r.output


def test_control_needs_rigorous(sim):
    r = run("solve", sim / "block.csv", "--method", "direct", "--config", sim / "postcal.yaml", "--control",
            sim / "control.csv")
    assert r.exit_code == 2 and "--method rigorous" in r.output


@pytest.mark.parametrize("text, message", [
    ("point,x,y\nA,1,2\n", "missing column 'z'"),
    ("point,x,y,z\nNOPE,1,2,3\n", "not in the block"),
    ("point,x,y,z\nP001_01,1,abc,3\n", "column y is not a number"),
    ("point,x,y,z,sx,sy,sz\nP001_01,1,2,3,0,0.1,0.1\n", "not positive"),
    ("point,x,y,z\nP001_01,1,2,3\nP001_01,1,2,3\n", "listed twice"),
    ("", "empty"),
])
def test_bad_control_file(sim, tmp_path, text, message):
    bad = tmp_path / "control.csv"
    bad.write_text(text)
    r = run("adjust", sim / "block.csv", "--control", bad)
    assert r.exit_code == 2, r.output
    assert message in r.output and str(bad) in r.output
    assert "Traceback" not in r.output


def test_bad_sim_config(tmp_path):
    cfg = tmp_path / "sim.yaml"
    cfg.write_text("flight:\n  strip: 3\n")
    r = run("simulate", "--config", cfg, "--out", tmp_path / "o")
    assert r.exit_code == 2 and "unknown key flight.strip" in r.output
