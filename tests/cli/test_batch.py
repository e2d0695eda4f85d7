"""postcal batch: isolation of failures, job keys for --resume, safe outputs, the summary, identical
results for any --jobs or a Dask cluster."""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from postcal.batch.jobs import discover
from postcal.batch.run import run_batch, run_one
from postcal.cli import main
from postcal.cli.batch import ProgressBar
from postcal.simulation import BlockSpec, simulate_block

from ..conftest import TRUE

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
COMMON = ("camera:\n  focal_length: 152.0\np_field:\n  x_node: 92.0\n  y_node: 90.0\n"
          "model:\n  sd_xy: 0.014\n  sd_z: 0.021\n")


def small_blocks(folder: Path, n: int, photos: int = 5) -> list[Path]:
    """n small simulated block folders b00, b01 ... (one strip, noisy) and folder/common.yaml."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "common.yaml").write_text(COMMON)
    out = []
    for i in range(n):
        table, _ = simulate_block(BlockSpec(strips=1, photos=photos, params=TRUE,
                                            model_noise=(0.02, 0.03), seed=i))
        d = folder / f"b{i:02d}"
        d.mkdir()
        table.to_csv(d / "block.csv", index=False)
        out.append(d)
    return out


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


def _outputs(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes()
            for p in sorted(out.glob("*/*")) if p.is_file()}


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
    assert "1 block failed" in r.output and "broken" in r.output
    for col in ("models", "tie_pairs", "sigma0", "rms_z_before_mm", "rms_z_after_mm", "phi1_mgon",
                "phi1_sd_mgon", "pa2_um", "pa2_sd_um", "seconds"):
        assert col in table


def test_all_good_exit_0_and_folder_config_overrides(blocks, tmp_path):
    out = tmp_path / "out"
    r = run("batch", blocks / "blockA", blocks / "loose.csv", "--out", out,
            "--config", blocks / "stripB" / "postcal.yaml")
    assert r.exit_code == 0, r.output
    assert "2 blocks: 2 ok" in r.output


def test_usage_error_exit_2(blocks, tmp_path):
    r = run("batch", blocks / "blockA", "--out", tmp_path / "o", "--jobs", 2, "--scheduler", "x:1")
    assert r.exit_code == 2


def test_unusable_output_folder_is_a_usage_error(blocks, tmp_path):
    (tmp_path / "file").write_text("")
    r = run("batch", blocks / "stripB", "--out", tmp_path / "file" / "o")
    assert r.exit_code == 2 and str(tmp_path / "file") in r.output
    assert "Traceback" not in r.output and r.exception is None or isinstance(r.exception, SystemExit)


def test_missing_or_bad_path_is_a_failure_row_not_an_abort(blocks, tmp_path):
    (blocks / "empty").mkdir()
    out = tmp_path / "o"
    r = run("batch", blocks / "nothing-here", blocks / "stripB", blocks / "empty", "--out", out)
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output
    table = pd.read_csv(out / "summary.csv")
    assert list(table["block"]) == ["nothing-here", "stripB", "empty"]
    assert list(table["status"]) == ["failed", "ok", "failed"]
    assert "no such block file or folder" in table.loc[0, "message"]
    assert "needs a block.csv" in table.loc[2, "message"]


def test_a_block_name_that_is_not_utf8_is_a_block_like_any_other(blocks, tmp_path):
    """``bl\\xf6ck.csv`` beside a plain block (R07: a traceback in batch/summary.py, no
    summary.csv, exit 1): both solved, the outputs in a folder of those bytes, the name shown
    escaped in summary.csv and the printed table."""
    name = os.fsdecode(b"bl\xf6ck")
    shutil.copy(blocks / "loose.csv", blocks / f"{name}.csv")
    out = tmp_path / "out"
    r = run("batch", blocks / f"{name}.csv", blocks / "loose.csv", "--out", out, "--jobs", 1,
            "--config", blocks / "stripB" / "postcal.yaml")
    assert r.exit_code == 0, r.output
    table = pd.read_csv(out / "summary.csv", encoding="utf-8")
    assert list(table["block"]) == ["bl\\xf6ck", "loose"] and list(table["status"]) == ["ok", "ok"]
    assert (out / name / "corrected.csv").is_file() and "bl\\xf6ck" in r.output
    assert table.loc[0, "sigma0"] == table.loc[1, "sigma0"]


def test_name_collision_is_a_usage_error_naming_both_paths(blocks, tmp_path):
    shutil.copy(blocks / "loose.csv", blocks / "stripB.csv")
    r = run("batch", blocks / "stripB", blocks / "stripB.csv", "--out", tmp_path / "o")
    assert r.exit_code == 2, r.output
    assert str(blocks / "stripB") in r.output and str(blocks / "stripB.csv") in r.output
    assert not (tmp_path / "o").exists()


def test_names_are_stable_when_the_arguments_are_reordered(blocks, tmp_path):
    out = tmp_path / "out"
    first = [blocks / "stripB", blocks / "blockA", blocks / "loose.csv"]
    common = ("--config", blocks / "stripB" / "postcal.yaml")
    assert run("batch", *first, "--out", out, *common).exit_code == 0
    r = run("batch", *first[::-1], "--out", out, "--resume", *common)
    assert r.exit_code == 0, r.output
    table = pd.read_csv(out / "summary.csv")
    assert list(table["block"]) == ["loose", "blockA", "stripB"]
    assert set(table["status"]) == {"skipped"}  # the same names for the same inputs
    for name, src in (("stripB", "stripB/block.csv"), ("blockA", "blockA/block.csv"),
                      ("loose", "loose.csv")):
        report = json.loads((out / name / "report.json").read_text())
        assert Path(report["source"]).resolve() == (blocks / src).resolve()


def _statuses(out: Path) -> dict[str, str]:
    table = pd.read_csv(out / "summary.csv")
    return dict(zip(table["block"], table["status"]))


def test_resume_reruns_exactly_what_changed(tmp_path):
    paths = small_blocks(tmp_path / "in", 5)
    common = tmp_path / "in" / "common.yaml"
    out = tmp_path / "out"
    args = ("batch", *paths, "--out", out, "--config", common, "--jobs", 2, "--method", "direct")
    assert run(*args).exit_code == 0
    stamps = {p.name: (out / p.name / "report.json").stat().st_mtime_ns for p in paths}
    # b00: new content; b01: its own postcal.yaml; b02: only touched; b03: a control.csv
    table = pd.read_csv(paths[0] / "block.csv")
    table.loc[3, "x"] += 0.05
    table.to_csv(paths[0] / "block.csv", index=False)
    (paths[1] / "postcal.yaml").write_text("estimation:\n  pairs: all\n")
    time.sleep(0.02)
    os.utime(paths[2] / "block.csv")
    (paths[3] / "control.csv").write_text("point,x,y,z\n")
    r = run(*args, "--resume")
    assert r.exit_code == 0, r.output
    assert _statuses(out) == {"b00": "ok", "b01": "ok", "b02": "skipped", "b03": "ok",
                              "b04": "skipped"}
    assert "2 skipped (up to date)" in r.output
    for name in ("b02", "b04"):
        assert (out / name / "report.json").stat().st_mtime_ns == stamps[name]
    table = pd.read_csv(out / "summary.csv")
    skipped = table[table["status"] == "skipped"]
    assert (skipped["message"] == "up to date").all() and skipped["seconds"].isna().all()
    assert not skipped["phi1_mgon"].isna().any()  # the values of the kept outputs
    # nothing changed: nothing reruns
    assert set(_statuses(out).values()) <= {"ok", "skipped"}
    assert run(*args, "--resume").exit_code == 0
    assert set(_statuses(out).values()) == {"skipped"}
    # the common configuration's content, then the method: everything reruns
    common.write_text(COMMON + "display:\n  angle_unit: cc\n")
    assert run(*args, "--resume").exit_code == 0
    assert set(_statuses(out).values()) == {"ok"}
    assert "phi1_cc" in pd.read_csv(out / "summary.csv")
    r = run(*args, "--resume", "--method", "rigorous")
    assert set(_statuses(out).values()) - {"failed"} == {"ok"}, r.output
    # a damaged output is not up to date
    (out / "b04" / "corrected.csv").write_text("x\n")
    run(*args, "--resume", "--method", "rigorous")
    assert _statuses(out)["b04"] == "ok" and _statuses(out)["b03"] in ("skipped", "failed")


def test_resume_reruns_when_an_option_changes(blocks, tmp_path):
    """--plots is part of the job key: asked for on --resume, the block reruns (its figures did
    not exist), then it is up to date."""
    pytest.importorskip("matplotlib")
    out = tmp_path / "out"
    args = ("batch", blocks / "stripB", "--out", out, "--jobs", 1, "--method", "direct")
    assert run(*args).exit_code == 0
    r = run(*args, "--resume", "--plots")
    assert r.exit_code == 0, r.output
    assert _statuses(out) == {"stripB": "ok"}
    assert (out / "stripB" / "figures" / "report.html").is_file()
    assert run(*args, "--resume", "--plots").exit_code == 0
    assert _statuses(out) == {"stripB": "skipped"}


def test_outputs_are_not_overwritten_without_force(blocks, tmp_path):
    out = tmp_path / "out"
    assert run("batch", blocks / "stripB", "--out", out).exit_code == 0
    before = (out / "summary.csv").read_bytes()
    r = run("batch", blocks / "stripB", "--out", out)
    assert r.exit_code == 2 and "summary.csv" in r.output and "--force" in r.output
    assert (out / "summary.csv").read_bytes() == before
    (out / "summary.csv").unlink()
    r = run("batch", blocks / "stripB", "--out", out)  # the block's folder is an output too
    assert r.exit_code == 2 and str(out / "stripB") in r.output
    assert run("batch", blocks / "stripB", "--out", out, "--force").exit_code == 0
    assert run("batch", blocks / "stripB", "--out", out, "--resume").exit_code == 0


@dataclass(frozen=True)
class Intruder:
    """A runner (what a worker calls for a block) beside which another run writes into the
    block's output folder after the batch started: before the block runs (``before``: a
    report.json) or while it is solved (``during``: a corrected.csv)."""

    before: frozenset = frozenset()
    during: frozenset = frozenset()

    def __call__(self, job, out_dir, *args, **kwargs) -> dict:
        import postcal.batch.run

        folder = Path(out_dir) / job.folder
        if job.name in self.before:
            folder.mkdir(exist_ok=True)
            (folder / "report.json").write_text("the other run's\n")
        real = postcal.batch.run.solve_action  # the solve action the block is run by

        def solve_and_intrude(*a, **k):
            solved = real.run(*a, **k)
            folder.mkdir(exist_ok=True)
            (folder / "corrected.csv").write_text("the other run's\n")
            return solved

        if job.name in self.during:
            postcal.batch.run.solve_action = SimpleNamespace(run=solve_and_intrude)
        try:
            return run_one(job, out_dir, *args, **kwargs)
        finally:
            postcal.batch.run.solve_action = real


def test_batch_holds_its_plan_to_the_end(tmp_path, monkeypatch):
    """Block folders that another run (a second batch on the same --out) wrote into after the
    start: never replaced nor removed without --force (R08: the later batch replaced them and
    exited 0); the block fails naming its folder, the others are written, and the batch exits
    2 as postcal solve does (docs/cli.md).  With --force they are replaced."""
    folders = small_blocks(tmp_path / "in", 3)
    out = tmp_path / "out"
    monkeypatch.setattr("postcal.batch.run.RUNNER", Intruder(before=frozenset({"b00"}),
                                                             during=frozenset({"b01"})))
    args = ("batch", *folders, "--out", out, "--jobs", 1, "--method", "direct", "--config",
            tmp_path / "in" / "common.yaml")
    r = run(*args)
    assert r.exit_code == 2, r.output
    assert re.search(r"postcal: error: .*out: block b00, b01: another run wrote into their "
                     r"folders after this batch started", r.output)
    assert sorted(p.name for p in (out / "b00").iterdir()) == ["report.json"]
    assert (out / "b00" / "report.json").read_text() == "the other run's\n"
    assert sorted(p.name for p in (out / "b01").iterdir()) == ["corrected.csv"]
    assert (out / "b01" / "corrected.csv").read_text() == "the other run's\n"
    assert (out / "b02" / "job.json").is_file()
    assert _statuses(out) == {"b00": "failed", "b01": "failed", "b02": "ok"}
    message = pd.read_csv(out / "summary.csv")["message"]
    assert str(out / "b00") in message[0] and "--force" in message[0]
    r = run(*args, "--force")
    assert r.exit_code == 0, r.output
    assert (out / "b01" / "job.json").is_file() and (out / "b00" / "corrected.csv").is_file()


def test_a_summary_written_meanwhile_is_not_replaced(tmp_path, monkeypatch):
    """summary.csv that another batch wrote after this one's start: kept, exit 2 naming it."""
    folders = small_blocks(tmp_path / "in", 1)
    out = tmp_path / "out"
    import postcal.cli.batch as cli_batch

    real = cli_batch.run_batch

    def then_another_summary(*a, **k):
        table = real(*a, **k)
        (out / "summary.csv").write_text("the other run's\n")
        return table

    monkeypatch.setattr(cli_batch, "run_batch", then_another_summary)
    r = run("batch", *folders, "--out", out, "--jobs", 1, "--method", "direct", "--config",
            tmp_path / "in" / "common.yaml")
    assert r.exit_code == 2 and "summary.csv: another process created this file" in r.output, r.output
    assert (out / "summary.csv").read_text() == "the other run's\n"


def test_summary_never_overwrites_an_input(blocks, tmp_path):
    shutil.copy(blocks / "loose.csv", blocks / "summary.csv")
    original = (blocks / "summary.csv").read_bytes()
    r = run("batch", blocks / "summary.csv", blocks / "loose.csv", "--out", blocks, "--force")
    assert r.exit_code == 2 and "summary.csv" in r.output and "input" in r.output
    r = run("batch", blocks / "loose.csv", "--out", blocks, "--force")  # the inputs' folder
    assert r.exit_code == 2 and "input" in r.output
    r = run("batch", blocks / "blockA", "--out", blocks, "--force")  # blocks/blockA is an input
    assert r.exit_code == 2 and "blockA" in r.output
    assert (blocks / "summary.csv").read_bytes() == original
    assert not (blocks / "blockA" / "report.json").exists()
    # a block named summary elsewhere is fine: its folder and summary.csv do not collide
    out = tmp_path / "o"
    r = run("batch", blocks / "summary.csv", "--out", out, "--config", blocks / "stripB" / "postcal.yaml")
    assert r.exit_code == 0, r.output
    assert (out / "summary" / "report.json").is_file()
    assert list(pd.read_csv(out / "summary.csv")["block"]) == ["summary"]
    assert (blocks / "summary.csv").read_bytes() == original


def test_a_block_folder_named_like_the_summary_is_refused_before_any_work(blocks, tmp_path):
    """A block folder named summary.csv: its output folder would be OUT/summary.csv, so the
    summary could not be written (after every block had run)."""
    folder = tmp_path / "in" / "summary.csv"
    shutil.copytree(blocks / "stripB", folder)
    out = tmp_path / "out"
    r = run("batch", folder, blocks / "loose.csv", "--out", out, "--config",
            blocks / "stripB" / "postcal.yaml", "--jobs", 1)
    assert r.exit_code == 2, r.output
    assert "summary.csv" in r.stderr and "rename" in r.stderr and "Traceback" not in r.output
    assert not out.exists() or not any(out.iterdir())  # nothing ran


def test_summary_units_and_rounding(blocks, tmp_path):
    out = tmp_path / "out"
    assert run("batch", blocks / "blockA", blocks / "stripB", "--out", out).exit_code == 0
    text = (out / "summary.csv").read_text()
    header = text.splitlines()[0].split(",")
    assert header[:5] == ["block", "status", "models", "tie_pairs", "sigma0"]
    for c in ("rms_x_before_mm", "rms_z_after_mm", "phi1_mgon", "phi1_sd_mgon", "kappa2_mgon",
              "pa2_um", "pa2_sd_um", "seconds"):
        assert c in header
    numbers = re.findall(r"-?\d+\.\d+", text)
    assert numbers and max(len(n.split(".")[1]) for n in numbers) <= 4  # no 17-digit floats
    table = pd.read_csv(out / "summary.csv")
    report = json.loads((out / "blockA" / "report.json").read_text())
    phi1 = report["block"]["parameters"]["phi1"]
    mgon = 200e3 / np.pi
    a = table.loc[0]
    assert a["phi1_sd_mgon"] == pytest.approx(phi1["sigma"] * mgon, rel=0.05)
    assert abs(a["phi1_mgon"] - phi1["value"] * mgon) <= 0.05 * phi1["sigma"] * mgon + 1e-12
    assert a["rms_z_before_mm"] == pytest.approx(1000 * report["discrepancies"]["rms_before"]["z"],
                                                 rel=5e-3)


def test_printed_table_every_parameter_at_most_100_columns(blocks, tmp_path):
    r = run("batch", blocks / "blockA", blocks / "stripB", blocks / "broken.csv", "--out",
            tmp_path / "o", "--method", "direct")
    assert r.exit_code == 1
    lines = r.stdout.splitlines()[:-1]  # the last one names the summary's path
    assert max(len(line) for line in lines) <= 100, max(lines, key=len)
    for name in ("phi1", "kappa1", "phi2", "omega2", "kappa2", "pa1", "pa2", "pa3", "pb13", "pa13"):
        assert f"{name} " in r.stdout, name
    assert "19.10 +- 0.11" in r.stdout  # blockA's phi1 in mgon with its sd


def slow_run(*args, **kwargs) -> dict:
    """A runner that takes a while (the progress display starts after one second)."""
    time.sleep(0.55)
    return run_one(*args, **kwargs)


def test_progress_past_a_second_and_quiet(blocks, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("postcal.batch.run.RUNNER", slow_run)
    args = ("batch", blocks / "stripB", blocks / "loose.csv", "--jobs", 1, "--config",
            blocks / "stripB" / "postcal.yaml")
    r = run(*args, "--out", tmp_path / "n")
    assert r.exit_code == 0 and r.stderr == "", r.stderr  # not a terminal: no progress
    monkeypatch.setattr("postcal.cli.options.on_terminal", lambda: True)
    r = run(*args, "--out", tmp_path / "a")
    assert r.exit_code == 0, r.output
    assert "blocks [" in r.stderr and "2/2" in r.stderr
    r = run(*args, "--out", tmp_path / "b", "-q")
    assert r.exit_code == 0 and r.stderr == ""
    bar = ProgressBar(delay=60)  # within the first second (here: minute) nothing is shown
    bar(1, 2)
    bar(2, 2)
    bar.close()
    assert capsys.readouterr().err == ""


def test_quiet_of_the_group_hides_the_progress_too(blocks, tmp_path, monkeypatch):
    """`postcal -q batch` means what `postcal batch -q` means (the bar read only the command's)."""
    monkeypatch.setattr("postcal.batch.run.RUNNER", slow_run)
    args = ("batch", blocks / "stripB", blocks / "loose.csv", "--jobs", 1, "--config",
            blocks / "stripB" / "postcal.yaml")
    monkeypatch.setattr("postcal.cli.options.on_terminal", lambda: True)
    r = run("-q", *args, "--out", tmp_path / "c")
    assert r.exit_code == 0, r.output
    assert r.stderr == "", r.stderr


def buggy_run(job, *args, **kwargs) -> dict:
    """A runner with a bug in the pipeline for the block named stripB."""
    import postcal.fit.solve

    real = postcal.fit.solve.solve
    if job.name == "stripB":
        postcal.fit.solve.solve = lambda *a, **k: {}["no such key"]
    try:
        return run_one(job, *args, **kwargs)
    finally:
        postcal.fit.solve.solve = real


def test_internal_error_is_distinct_from_input_error(blocks, tmp_path, monkeypatch):
    monkeypatch.setattr("postcal.batch.run.RUNNER", buggy_run)
    out = tmp_path / "o"
    r = run("batch", blocks / "stripB", blocks / "broken.csv", blocks / "loose.csv", "--out", out,
            "--jobs", 1, "--config", blocks / "stripB" / "postcal.yaml")
    assert r.exit_code == 1 and "Traceback" not in r.output
    table = pd.read_csv(out / "summary.csv")
    assert list(table["status"]) == ["error", "failed", "ok"]
    assert table.loc[0, "message"].startswith("internal error: KeyError:")
    assert "no such key" in table.loc[0, "message"]
    assert not table.loc[1, "message"].startswith("internal error")
    assert "1 internal error;" in r.output and "1 failed" in r.output


def test_results_do_not_depend_on_jobs(blocks, tmp_path):
    paths = [blocks / "blockA", blocks / "stripB", blocks / "loose.csv"]
    for n in (1, 2):
        r = run("batch", *paths, "--out", tmp_path / f"j{n}", "--jobs", n,
                "--config", blocks / "stripB" / "postcal.yaml")
        assert r.exit_code == 0, r.output
    one, two = _outputs(tmp_path / "j1"), _outputs(tmp_path / "j2")
    assert len(one) == 9 and one == two  # corrected.csv, report.json, job.json byte for byte
    a = pd.read_csv(tmp_path / "j1" / "summary.csv").drop(columns="seconds")
    b = pd.read_csv(tmp_path / "j2" / "summary.csv").drop(columns="seconds")
    pd.testing.assert_frame_equal(a, b)


def blas_env_run(job, *args, **kwargs) -> dict:
    """A runner reporting the BLAS thread settings of its worker."""
    row = run_one(job, *args, **kwargs)
    row["message"] = ",".join(os.environ.get(k, "unset")
                              for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"))
    return row


def test_workers_use_one_blas_thread(blocks, tmp_path):
    jobs = discover([blocks / "stripB", blocks / "loose.csv"])
    before = os.environ.get("OPENBLAS_NUM_THREADS")
    for n in (1, 2):
        table = run_batch(jobs, str(tmp_path / f"o{n}"), None, n_jobs=n, runner=blas_env_run)
        assert list(table["message"]) == ["1,1", "1,1"]
    assert os.environ.get("OPENBLAS_NUM_THREADS") == before  # the parent's own setting is kept


def test_dask_local_cluster_equals_local_run(blocks, tmp_path):
    distributed = pytest.importorskip("distributed")
    jobs = discover([blocks / "blockA", blocks / "stripB"])
    local = run_batch(jobs, str(tmp_path / "local"), None, n_jobs=1)
    # dashboard on a free port: None still binds the default 8787, which another run on a shared
    # machine may hold (the cluster then fails to start)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as cluster:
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
    assert r.exit_code == 2 and "pip install -e '.[dask]'" in r.output
    assert "postcal[" not in r.output  # cannot be installed from an index: not published


def test_plots_per_block(blocks, tmp_path):
    pytest.importorskip("matplotlib")
    r = run("batch", blocks / "stripB", "--out", tmp_path / "o", "--jobs", 1, "--plots")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "o" / "stripB" / "figures" / "report.html").is_file()
    job = json.loads((tmp_path / "o" / "stripB" / "job.json").read_text())
    assert "figures/report.html" in job["outputs"]


def test_a_block_gives_what_postcal_solve_writes(tmp_path):
    """One solve action: batch's corrected.csv and report.json are those of postcal solve, with
    the rows of a rejected tie pair written uncorrected and counted (batch used to correct them)."""
    d = tmp_path / "in" / "far"
    d.mkdir(parents=True)
    shutil.copy(SAMPLES / "strip" / "postcal.yaml", d / "postcal.yaml")
    t = pd.read_csv(SAMPLES / "strip" / "block.csv", dtype=str)
    t.loc[20, "x"] = repr(float(t.loc[20, "x"]) + 10_000.0)
    t.to_csv(d / "block.csv", index=False)
    r = run("solve", d / "block.csv", "--config", d / "postcal.yaml", "-o", tmp_path / "c.csv",
            "--report", tmp_path / "r.json")
    assert r.exit_code == 0, r.output
    r = run("batch", d, "--out", tmp_path / "out", "--jobs", 1)
    assert r.exit_code == 0, r.output
    assert (tmp_path / "out" / "far" / "corrected.csv").read_bytes() == (tmp_path / "c.csv").read_bytes()
    solved = json.loads((tmp_path / "r.json").read_text())
    batched = json.loads((tmp_path / "out" / "far" / "report.json").read_text())
    assert batched["uncorrected_rows"]["blunder"] > 0
    assert batched == solved


@pytest.mark.parametrize("method", ["direct", "rigorous"])
def test_batch_writes_blunders_uncorrected_as_solve_does(blocks, tmp_path, method):
    """A tie point 10 km off: batch's corrected.csv is solve's -o (the rejected pair's rows and
    the point outside its model uncorrected, with correction_flag), and its report counts them."""
    folder = tmp_path / "far"
    shutil.copytree(blocks / "stripB", folder)
    t = pd.read_csv(folder / "block.csv", dtype=str)
    t.loc[20, "x"] = repr(float(t.loc[20, "x"]) + 10_000.0)
    t.to_csv(folder / "block.csv", index=False)
    out = tmp_path / "out"
    r = run("batch", folder, "--out", out, "--jobs", 1, "--method", method)
    assert r.exit_code == 0, r.output
    s = run("solve", folder / "block.csv", "--config", folder / "postcal.yaml", "--method", method,
            "-o", tmp_path / "solve.csv", "--report", tmp_path / "solve.json")
    assert s.exit_code == 0, s.output
    assert (out / "far" / "corrected.csv").read_bytes() == (tmp_path / "solve.csv").read_bytes()
    flags = pd.read_csv(out / "far" / "corrected.csv", dtype={"correction_flag": str},
                        keep_default_na=False)["correction_flag"]
    assert (flags == "blunder").any() and (flags == "outside_model").sum() == 1
    counts = json.loads((out / "far" / "report.json").read_text())["uncorrected_rows"]
    assert counts == json.loads((tmp_path / "solve.json").read_text())["uncorrected_rows"]
    assert counts == {"blunder": int((flags == "blunder").sum()), "outside_model": 1}
