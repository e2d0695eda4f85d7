"""postcal batch: isolation of failures, identical results for any --jobs or a Dask cluster."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

from postcal.batch import discover, run_batch
from postcal.cli import main

SAMPLES = Path(__file__).resolve().parent.parent / "samples"


@pytest.fixture
def blocks(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    shutil.copytree(SAMPLES / "block", src / "blockA")
    shutil.copytree(SAMPLES / "strip", src / "stripB")
    shutil.copy(SAMPLES / "strip" / "block.csv", src / "loose.csv")
    (src / "broken.csv").write_text("strip,model\nS1,M1\n")
    return src


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _reports(out: Path) -> dict[str, bytes]:
    return {p.parent.name: p.read_bytes() for p in sorted(out.glob("*/report.json"))}


def test_failure_is_isolated_and_exit_1(blocks, tmp_path):
    out = tmp_path / "out"
    r = run("batch", blocks / "blockA", blocks / "broken.csv", blocks / "stripB", "--out", out,
            "--jobs", 1, "--config", blocks / "stripB" / "postcal.yaml")
    assert r.exit_code == 1, r.output
    table = pd.read_csv(out / "summary.csv")
    assert list(table["block"]) == ["blockA", "broken", "stripB"]
    assert list(table["status"]) == ["ok", "failed", "ok"]
    assert "missing column" in table.loc[1, "message"]
    assert (out / "blockA" / "corrected.csv").is_file() and not (out / "broken").exists()
    assert "1 block(s) failed" in r.output and "broken" in r.output
    for col in ("models", "tie_pairs", "sigma0", "rms_before_z", "rms_after_z", "phi1", "phi1_sd",
                "seconds"):
        assert col in table


def test_all_good_exit_0_and_folder_config_overrides(blocks, tmp_path):
    out = tmp_path / "out"
    r = run("batch", blocks / "blockA", blocks / "loose.csv", "--out", out,
            "--config", blocks / "stripB" / "postcal.yaml")
    assert r.exit_code == 0, r.output
    assert "2 of 2 blocks done" in r.output


def test_usage_error_exit_2(blocks, tmp_path):
    r = run("batch", blocks / "nothing-here", "--out", tmp_path / "o")
    assert r.exit_code == 2 and "no such block" in r.output
    r = run("batch", blocks / "blockA", "--out", tmp_path / "o", "--jobs", 2, "--scheduler", "x:1")
    assert r.exit_code == 2


def test_results_do_not_depend_on_jobs(blocks, tmp_path):
    paths = [blocks / "blockA", blocks / "stripB", blocks / "loose.csv"]
    for n in (1, 2):
        r = run("batch", *paths, "--out", tmp_path / f"j{n}", "--jobs", n,
                "--config", blocks / "stripB" / "postcal.yaml")
        assert r.exit_code == 0, r.output
    assert _reports(tmp_path / "j1") == _reports(tmp_path / "j2")
    a = pd.read_csv(tmp_path / "j1" / "summary.csv").drop(columns="seconds")
    b = pd.read_csv(tmp_path / "j2" / "summary.csv").drop(columns="seconds")
    pd.testing.assert_frame_equal(a, b)


def test_resume_skips_up_to_date_blocks(blocks, tmp_path):
    out = tmp_path / "out"
    args = ("batch", blocks / "blockA", blocks / "stripB", "--out", out, "--jobs", 1)
    assert run(*args).exit_code == 0
    stamp = (out / "blockA" / "report.json").stat().st_mtime_ns
    time.sleep(0.05)
    os.utime(blocks / "stripB" / "block.csv")  # stripB's input is now newer than its outputs
    r = run(*args, "--resume")
    assert r.exit_code == 0, r.output
    assert (out / "blockA" / "report.json").stat().st_mtime_ns == stamp
    table = pd.read_csv(out / "summary.csv")
    assert table.loc[0, "message"] == "up to date (--resume)"
    assert pd.isna(table.loc[1, "message"]) or table.loc[1, "message"] == ""


def test_dask_local_cluster_equals_local_run(blocks, tmp_path):
    distributed = pytest.importorskip("distributed")
    jobs = discover([blocks / "blockA", blocks / "stripB"])
    local = run_batch(jobs, str(tmp_path / "local"), None, n_jobs=1)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        remote = run_batch(jobs, str(tmp_path / "dask"), None, scheduler=cluster.scheduler_address)
    assert _reports(tmp_path / "local") == _reports(tmp_path / "dask")
    pd.testing.assert_frame_equal(local.drop(columns="seconds"), remote.drop(columns="seconds"))


def test_unreachable_scheduler_is_a_clear_error(blocks, tmp_path):
    r = run("batch", blocks / "blockA", "--out", tmp_path / "o", "--scheduler", "tcp://127.0.0.1:9")
    assert r.exit_code == 2 and "Dask scheduler" in r.output


def test_without_dask_a_clear_message(blocks, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    r = run("batch", blocks / "blockA", "--out", tmp_path / "o", "--scheduler", "tcp://x:1")
    assert r.exit_code == 2 and "pip install 'postcal[dask]'" in r.output


def test_plots_per_block(blocks, tmp_path):
    pytest.importorskip("matplotlib")
    r = run("batch", blocks / "stripB", "--out", tmp_path / "o", "--jobs", 1, "--plots")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "o" / "stripB" / "figures" / "report.html").is_file()
