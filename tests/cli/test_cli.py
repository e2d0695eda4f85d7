"""The command line with click's CliRunner: options, outputs, exit codes and messages."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from postcal.cli import main

SAMPLES = Path(__file__).resolve().parents[2] / "samples"


@pytest.fixture
def work(tmp_path):
    for name in ("block.csv", "postcal.yaml", "truth.json"):
        shutil.copy(SAMPLES / "block" / name, tmp_path / name)
    return tmp_path


def run(*args, input=None):
    return CliRunner().invoke(main, [str(a) for a in args], input=input)


def test_solve_prints_summary(work):
    r = run("solve", work / "block.csv", "--method", "direct", "--config", work / "postcal.yaml")
    assert r.exit_code == 0, r.output
    for section in ("[[Input]]", "[[Strips]]", "[[Congruency]]", "[[Statistics]] block",
                    "[[Parameters]]", "[[Correlations]]", "mgon"):
        assert section in r.output


def test_outputs_schema_and_values(work):
    out, rep = work / "corrected.csv", work / "report.json"
    before = (work / "block.csv").read_bytes()
    r = run("solve", work / "block.csv", "--method", "direct", "--config", work / "postcal.yaml", "-o", out,
            "--report", rep)
    assert r.exit_code == 0, r.output
    assert (work / "block.csv").read_bytes() == before  # the input is never modified
    src, cor = pd.read_csv(work / "block.csv"), pd.read_csv(out)
    assert list(cor.columns) == list(src.columns) + ["dx", "dy", "dz", "correction_flag"]
    assert len(cor) == len(src) and (cor["point"] == src["point"]).all()
    np.testing.assert_allclose(cor[["x", "y", "z"]].to_numpy(),
                               src[["x", "y", "z"]].to_numpy() + cor[["dx", "dy", "dz"]].to_numpy(),
                               atol=1e-6)
    pc = src["kind"] == "pc"
    assert (cor.loc[pc, ["dx", "dy", "dz"]] == 0).all().all()
    report = json.loads(rep.read_text())
    truth = json.loads((work / "truth.json").read_text())["parameters"]
    p = report["block"]["parameters"]["phi1"]
    assert p["status"] == "estimated" and p["unit"] == "rad"
    assert abs(p["value"] - truth["phi1"]) < 3 * p["sigma"]
    assert report["block"]["parameters"]["pb2"]["status"] == "not_estimable"
    assert report["block"]["parameters"]["pb2"]["value"] is None
    assert set(report["strips"]) == {"S1", "S2", "S3", "S4"}
    assert "phi1" in report["strips"]["S2"]["parameters"]
    for key in ("sigma0", "dof"):
        assert key in report["block"]
    assert report["congruency"]["overall"]["congruent"] is True
    assert set(report["discrepancies"]["rms_after"]) == {"x", "y", "z"}
    assert report["discrepancies"]["rms_after"]["z"] < 0.2 * report["discrepancies"]["rms_before"]["z"]
    # the corrected file is itself valid input, and correcting it again changes little
    r2 = run("solve", out, "--method", "direct", "--config", work / "postcal.yaml", "-o", work / "again.csv")
    assert r2.exit_code == 0, r2.output
    again = pd.read_csv(work / "again.csv")
    assert np.abs(again["dz"] - cor["dz"]).max() < 0.1 * np.abs(cor["dz"]).max()


def test_same_input_gives_byte_identical_outputs(work):
    for k in (1, 2):
        r = run("solve", work / "block.csv", "--method", "direct", "--config", work / "postcal.yaml", "-o",
                work / f"c{k}.csv", "--report", work / f"r{k}.json")
        assert r.exit_code == 0
    assert (work / "c1.csv").read_bytes() == (work / "c2.csv").read_bytes()
    assert (work / "r1.json").read_bytes() == (work / "r2.json").read_bytes()


def test_existing_output_needs_force(work):
    out = work / "corrected.csv"
    out.write_text("keep me\n")
    r = run("solve", work / "block.csv", "--method", "direct", "--config", work / "postcal.yaml", "-o", out)
    assert r.exit_code == 2 and "--force" in r.output
    assert out.read_text() == "keep me\n"
    r = run("solve", work / "block.csv", "--method", "direct", "--config", work / "postcal.yaml", "-o", out, "--force")
    assert r.exit_code == 0 and out.read_text().startswith("strip,model,point")


def test_never_overwrites_the_input(work):
    r = run("solve", work / "block.csv", "--method", "direct", "--config", work / "postcal.yaml", "-o",
            work / "block.csv", "--force")
    assert r.exit_code == 2 and "input" in r.output


def test_stdin_and_stdout(work):
    text = (work / "block.csv").read_text()
    r = run("solve", "-", "--method", "direct", "--config", work / "postcal.yaml", "--report", "-", input=text)
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["block"]["dof"] > 0


def test_focal_length_option_and_missing(work):
    r = run("solve", work / "block.csv", "--method", "direct")
    assert r.exit_code == 2 and "focal length" in r.output and "Traceback" not in r.output
    r = run("solve", work / "block.csv", "--method", "direct", "--focal-length", "152")
    assert r.exit_code == 0, r.output
    r = run("solve", work / "block.csv", "--method", "direct", "--focal-length", "-3")
    assert r.exit_code == 2 and "must be positive" in r.output


def test_pairs_and_params_options(work):
    r = run("solve", work / "block.csv", "--method", "direct", "--config", work / "postcal.yaml", "--pairs",
            "same-strip", "--params", "phi1,kappa1,phi2,omega2,kappa2,pa13,pa2", "--report",
            work / "r.json")
    assert r.exit_code == 0, r.output
    report = json.loads((work / "r.json").read_text())
    params = report["block"]["parameters"]
    assert params["pa13"]["status"] == "tied" and params["pb2"]["status"] == "fixed"
    assert report["config"]["estimation"]["pairs"] == "same-strip"
    r = run("solve", work / "block.csv", "--method", "direct", "--config", work / "postcal.yaml", "--params", "phi7")
    assert r.exit_code == 2 and "unknown parameter" in r.output
    r = run("solve", work / "block.csv", "--method", "direct", "--pairs", "some")
    assert r.exit_code == 2


def test_paper_params_report_not_estimable(work):
    r = run("solve", work / "block.csv", "--method", "direct", "--config", work / "postcal.yaml", "--params", "paper",
            "--pairs", "same-strip")
    assert r.exit_code == 0, r.output
    assert "pd13" in r.output and "not_estimable" in r.output


@pytest.mark.parametrize("content, message", [
    ("", "empty"),
    ("strip;model;point;x;y;z\n1;2;3;4;5;6\n", "delimiter"),
    ("strip,model,point,x,y\n1,2,3,4,5\n", "missing column 'z'"),
    ("strip,model,point,kind,x,y,z\nS1,M1,P1,pc,0,0,1520\nS1,M1,P2,pc,abc,0,1520\n",
     "line 3: column x is not a number"),
    ("strip,model,point,kind,x,y,z\nS1,M1,P1,pc,0,0,1520\nS1,M1,P2,pc,1,0\n", "line 3"),
    ("strip,model,point,x,y,z\nS1,M1,P1,0,0,\n", "missing, NaN or infinite"),
])
def test_bad_files_exit_2_without_traceback(work, content, message):
    bad = work / "bad.csv"
    bad.write_text(content)
    r = run("solve", bad, "--method", "direct", "--config", work / "postcal.yaml", "-o", work / "out.csv")
    assert r.exit_code == 2 and message in r.output and str(bad) in r.output
    assert "Traceback" not in r.output
    assert not (work / "out.csv").exists()


def test_bad_config_exit_2(work):
    cfg = work / "bad.yaml"
    cfg.write_text("camera:\n  focal_lenght: 152\n")
    r = run("solve", work / "block.csv", "--method", "direct", "--config", cfg)
    assert r.exit_code == 2 and "focal_length" in r.output and str(cfg) in r.output
    r = run("solve", work / "block.csv", "--method", "direct", "--config", work / "nope.yaml")
    assert r.exit_code == 2 and "no such" in r.output


def test_missing_block_file(work):
    r = run("solve", work / "nope.csv", "--method", "direct", "--focal-length", "152")
    assert r.exit_code == 2 and "no such file" in r.output


def test_nothing_estimable_exits_1(work):
    strip = SAMPLES / "strip"
    r = run("solve", strip / "block.csv", "--method", "direct", "--config", strip / "postcal.yaml", "--params", "pb2")
    assert r.exit_code == 1 and "none of the requested parameters is estimable" in r.output
    assert "Traceback" not in r.output


def test_no_tie_pairs_exits_2(work):
    src = pd.read_csv(work / "block.csv")
    tie = src["kind"] != "pc"
    src.loc[tie, "point"] = src.loc[tie, "point"] + "_" + src.loc[tie, "model"]
    src.to_csv(work / "lonely.csv", index=False)
    r = run("solve", work / "lonely.csv", "--method", "direct", "--config", work / "postcal.yaml")
    assert r.exit_code == 2 and "no tie pairs" in r.output


def test_version_and_help():
    assert run("--version").exit_code == 0
    r = run("solve", "--help")
    assert r.exit_code == 0 and "--force" in r.output
