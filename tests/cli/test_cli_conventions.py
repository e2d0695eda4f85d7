"""One set of conventions for every command (docs/cli.md): -v/-q/-V on the group, examples in
every --help, errors as 'postcal: error:' with exit 2 and no traceback, '-' for stdin/stdout
with the summary moved to stderr, --force, forgiving headers, CSV numbers without float noise."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner

from postcal import __version__
from postcal.cli import main

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
STRIP = SAMPLES / "strip"
COMMANDS = (["solve"], ["adjust"], ["simulate"], ["report"], ["batch"], ["form"], ["predict"],
            ["predict", "block"], ["predict", "polynomial"], ["predict", "resection"])


def run(*args, input=None):
    return CliRunner().invoke(main, [str(a) for a in args], input=input)


@pytest.fixture
def work(tmp_path):
    for name in ("block.csv", "postcal.yaml"):
        shutil.copy(STRIP / name, tmp_path / name)
    return tmp_path


def test_verbosity_and_version_on_the_group(work):
    for flags in (["-v"], ["-q"], ["-qq"], ["-vv"]):
        r = run(*flags, "solve", work / "block.csv", "--config", work / "postcal.yaml")
        assert r.exit_code == 0, (flags, r.output)
        assert "[[Parameters]]" in r.stdout
    r = run("-V")
    assert r.exit_code == 0 and __version__ in r.stdout
    # the command still accepts them (the same meaning)
    assert run("solve", work / "block.csv", "--method", "direct",
        "--config", work / "postcal.yaml", "-q").exit_code == 0


def test_quiet_silences_warnings_and_verbose_adds_info(work):
    loud = run("adjust", work / "block.csv")
    assert loud.exit_code == 0 and "postcal: warning: no control" in loud.stderr
    quiet = run("-q", "adjust", work / "block.csv")
    assert quiet.exit_code == 0 and quiet.stderr == ""
    info = run("-v", "solve", work / "block.csv", "--config", work / "postcal.yaml")
    assert "postcal: info:" in info.stderr


def test_every_command_is_in_the_list():
    import click

    ctx = click.Context(main)
    listed = {tuple(c) for c in COMMANDS}
    for name in main.list_commands(ctx):
        assert (name,) in listed, name  # form had no examples and was not checked


@pytest.mark.parametrize("cmd", COMMANDS, ids=" ".join)
def test_every_help_has_examples_and_fits(cmd):
    r = run(*cmd, "-h")
    assert r.exit_code == 0, r.output
    assert "Example" in r.stdout, cmd
    assert "-v, --verbose" not in r.stdout  # on the group only
    assert max(len(line) for line in r.stdout.splitlines()) <= 100


def test_top_level_help_lists_every_command_untruncated():
    r = run("-h")
    assert r.exit_code == 0
    block = r.stdout.split("Commands:")[1].split("Examples")[0]
    lines = [line for line in block.splitlines() if line.strip()]
    assert len(lines) == 7  # adjust, batch, form, predict, report, simulate, solve
    assert not any(line.rstrip().endswith("...") for line in lines), lines
    assert "-V, --version" in r.stdout and "-q, --quiet" in r.stdout


@pytest.mark.parametrize("args, code", [
    (["solve", "missing.csv"], 2),
    (["solve", "--no-such-option"], 2),
    (["adjust", "missing.csv"], 2),
    (["report", "missing.json", "--out", "x"], 2),
    (["predict", "block"], 2),
    (["predict", "block", "--sim", ""], 2),  # an empty path: was read_block(None), a traceback
])
def test_errors_have_the_prefix_and_no_traceback(tmp_path, args, code):
    r = CliRunner().invoke(main, args)
    assert r.exit_code == code, r.output
    assert "postcal: error:" in r.stderr and "Traceback" not in r.output
    assert r.stdout == ""


def test_headers_in_any_case_and_with_spaces(work):
    src = (work / "block.csv").read_text().splitlines()
    header = ", ".join(c.capitalize() for c in src[0].split(","))
    (work / "spaced.csv").write_text("\n".join([header] + [r.replace(",", ", ") for r in src[1:]]) + "\n")
    a = run("solve", work / "block.csv", "--method", "direct",
        "--config", work / "postcal.yaml", "--report", work / "a.json")
    b = run("solve", work / "spaced.csv", "--method", "direct",
        "--config", work / "postcal.yaml", "--report", work / "b.json")
    assert a.exit_code == 0 and b.exit_code == 0, b.output
    ra, rb = (json.loads((work / f).read_text()) for f in ("a.json", "b.json"))
    assert ra["block"]["parameters"] == rb["block"]["parameters"]


def test_config_from_stdin(work):
    r = run("solve", work / "block.csv", "--method", "direct",
        "--config", "-", input=(work / "postcal.yaml").read_text())
    assert r.exit_code == 0, r.output
    assert "[[Parameters]]" in r.stdout


def test_dash_output_moves_the_summary_to_stderr(work):
    r = run("solve", work / "block.csv", "--method", "direct", "--config", work / "postcal.yaml", "-o", "-")
    assert r.exit_code == 0, r.output
    assert r.stdout.splitlines()[0].startswith("strip,model,point")
    assert "[[Parameters]]" in r.stderr and "[[Parameters]]" not in r.stdout
    q = run("-q", "solve", work / "block.csv", "--config", work / "postcal.yaml", "--report", "-")
    assert json.loads(q.stdout)["block"]["dof"] > 0 and q.stderr == ""
    a = run("adjust", work / "block.csv", "-o", "-")
    assert a.exit_code == 0 and "[[Adjustment]]" in a.stderr
    assert a.stdout.startswith("strip,model,point")


def test_csv_numbers_without_float_noise(work):
    out = work / "corrected.csv"
    r = run("solve", work / "block.csv", "--method", "direct", "--config", work / "postcal.yaml", "-o", out)
    assert r.exit_code == 0, r.output
    text = out.read_text()
    assert "e-1" not in text  # no 1.3877787807814457e-17 for a zero
    t = pd.read_csv(out)
    assert (t.loc[t["kind"] == "pc", ["dx", "dy", "dz"]] == 0).all().all()
    longest = max(len(v) for line in text.splitlines()[1:] for v in line.split(",")[4:])
    assert longest <= 17, longest  # 14 significant digits, a sign and "0."


@pytest.mark.parametrize("make", ["solve", "adjust", "simulate", "predict", "report"])
def test_force_protects_every_output(work, make):
    def cmd(*extra):
        if make == "solve":
            return run("solve", work / "block.csv", "--method", "direct", "--config", work / "postcal.yaml", "-o",
                       work / "out.csv", *extra)
        if make == "adjust":
            return run("adjust", work / "block.csv", "-o", work / "out.csv", *extra)
        if make == "simulate":
            return run("simulate", "--out", work / "sim", *extra)
        if make == "predict":
            return run("predict", "block", work / "block.csv", "--config", work / "postcal.yaml",
                       "--json", work / "p.json", *extra)
        return run("report", work / "r.json", "--out", work / "fig", *extra)

    if make == "report":
        pytest.importorskip("matplotlib")
        assert run("solve", work / "block.csv", "--method", "direct", "--config", work / "postcal.yaml", "--report",
                   work / "r.json").exit_code == 0
    assert cmd().exit_code == 0
    again = cmd()
    assert again.exit_code == 2 and "--force" in again.stderr and "postcal: error:" in again.stderr
    assert cmd("--force").exit_code == 0


def test_angles_on_screen_in_the_display_unit_and_si_in_files(work):
    r = run("solve", work / "block.csv", "--method", "direct",
        "--config", work / "postcal.yaml", "--report", work / "r.json")
    rep = json.loads((work / "r.json").read_text())
    phi1 = rep["block"]["parameters"]["phi1"]
    assert phi1["unit"] == "rad" and abs(phi1["value"]) < 0.01
    assert "mgon" in r.stdout
    from postcal.report.text import decimals

    k = 200e3 / 3.141592653589793
    d = decimals(phi1["sigma"] * k)
    row = f"phi1 {phi1['value'] * k:.{d}f} {phi1['sigma'] * k:.{d}f}"
    assert row in " ".join(r.stdout.split()), row


def _options(group, path=()):
    """(command path, option) for every visible option of every command below ``group``."""
    import click

    ctx = click.Context(group)
    for name in group.list_commands(ctx):
        cmd = group.get_command(ctx, name)
        if isinstance(cmd, click.Group):
            yield from _options(cmd, (*path, name))
            continue
        for p in cmd.params:
            if isinstance(p, click.Option) and not p.hidden:
                yield (*path, name), p


def test_points_is_an_output_on_every_command():
    """--points was an output in solve/adjust and an input in predict: one flag, one meaning."""
    seen = [(cmd, p.help or "") for cmd, p in _options(main) if "--points" in p.opts]
    assert {c for c, _ in seen} >= {("solve",), ("adjust",)}
    for cmd, text in seen:
        assert text.startswith("Output"), (cmd, text)
    inputs = {cmd for cmd, p in _options(main) if "--image-points" in p.opts}
    assert inputs == {("predict", "polynomial"), ("predict", "resection")}


@pytest.mark.parametrize("sub", ["polynomial", "resection"])
def test_points_given_to_predict_names_the_input_flag(tmp_path, sub):
    pts = tmp_path / "p.csv"
    pts.write_text("x,y\n-90,-60\n0,-60\n90,-60\n-90,0\n0,0\n90,0\n-90,60\n0,60\n90,60\n")
    extra = ["--degree", "1"] if sub == "polynomial" else ["--focal-length", "152", "--height", "1520"]
    r = run("predict", sub, "--points", pts, *extra)
    assert r.exit_code == 2 and "--image-points" in r.stderr and "Traceback" not in r.output
    assert run("predict", sub, "--image-points", pts, *extra).exit_code == 0


@pytest.mark.parametrize("value", ["1e-9", "1e9"])
def test_focal_length_has_one_range_on_every_command(work, value):
    pts = work / "p.csv"
    pts.write_text("x,y\n-90,-60\n0,-60\n90,-60\n-90,0\n0,0\n90,0\n-90,60\n0,60\n90,60\n")
    for args in (["solve", work / "block.csv"],
                 ["predict", "resection", "--image-points", pts, "--height", "1520"]):
        r = run(*args, "--focal-length", value)
        assert r.exit_code == 2 and "between 1 and 5000 mm" in r.stderr, (args, r.output)


# --- the environment (docs/cli.md, "Environment") ---------------------------------------------

@pytest.mark.parametrize("value", ["abc", "-1", "1e3", "5000", "2.5"])
def test_a_bad_threads_variable_is_named_not_taken_for_the_option(work, monkeypatch, value):
    """POSTCAL_THREADS=abc (-1, 1e3, ...): exit 2 naming $POSTCAL_THREADS and its value (R15:
    "Invalid value for '--threads'", an option never given); --threads given: the variable is
    not read."""
    monkeypatch.setenv("POSTCAL_THREADS", value)
    r = run("solve", work / "block.csv", "--config", work / "postcal.yaml", "--method", "direct")
    assert r.exit_code == 2 and r.exception is None or isinstance(r.exception, SystemExit), r.output
    assert f"postcal: error: $POSTCAL_THREADS is '{value}'" in r.output, r.output
    assert "--threads" not in r.output and "Traceback" not in r.output
    r = run("--threads", "1", "solve", work / "block.csv", "--config", work / "postcal.yaml",
            "--method", "direct")
    assert r.exit_code == 0, r.output


@pytest.mark.parametrize("value", ["", " ", "2", " auto "])
def test_threads_variable_empty_is_unset(work, monkeypatch, value):
    monkeypatch.setenv("POSTCAL_THREADS", value)
    r = run("solve", work / "block.csv", "--config", work / "postcal.yaml", "--method", "direct")
    assert r.exit_code == 0, r.output


def test_a_bad_factor_variable_is_named(work, monkeypatch):
    """POSTCAL_FACTOR=bogus, or cholmod or subblocks without cvxopt: exit 2 naming $POSTCAL_FACTOR (R11: a
    ValueError or ImportError traceback); a valid one runs."""
    import importlib.util

    args = ("solve", work / "block.csv", "--config", work / "postcal.yaml")
    monkeypatch.setenv("POSTCAL_FACTOR", "bogus")
    r = run(*args)
    assert r.exit_code == 2 and "postcal: error: $POSTCAL_FACTOR is 'bogus'; set it to one of " \
                                 "auto, banded, superlu, cholmod, subblocks" in r.output, r.output
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "cvxopt" else real(name, *a))
    for method in ("cholmod", "subblocks"):
        monkeypatch.setenv("POSTCAL_FACTOR", method)
        r = run(*args)
        assert r.exit_code == 2 and f"$POSTCAL_FACTOR is '{method}', which needs the cvxopt " \
            "package" in r.output, r.output
    monkeypatch.setenv("POSTCAL_FACTOR", "superlu")
    assert run(*args).exit_code == 0


def test_every_environment_variable_is_documented_and_read_in_one_place():
    """Every variable of postcal.threads.ENVIRONMENT is in the table of docs/cli.md, section
    Environment, and the package reads the environment nowhere else (writing the BLAS
    variables, and saving them to restore them, is not reading a setting)."""
    import ast
    import re

    from postcal.threads import ENVIRONMENT

    docs = (SAMPLES.parent / "docs" / "cli.md").read_text()
    section = docs.split("## Environment", 1)[1].split("\n## ", 1)[0]
    assert set(re.findall(r"^\| `([A-Z_]+)` \|", section, flags=re.M)) == set(ENVIRONMENT)
    reads = []
    for path in sorted((SAMPLES.parent / "postcal").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            call = isinstance(node, ast.Call) and ast.unparse(node.func) in ("os.environ.get",
                                                                             "os.getenv")
            item = isinstance(node, ast.Subscript) and ast.unparse(node.value) == "os.environ" \
                and isinstance(node.ctx, ast.Load)
            if call or item:
                reads.append(f"{path.relative_to(SAMPLES.parent)}: {ast.unparse(node)}")
    assert reads == ["postcal/batch/workers.py: os.environ.get(k)",
                     "postcal/threads.py: os.environ.get(name, '')"], reads


@pytest.mark.parametrize("args, names", [
    (["solve", "-", "--config", "-"], "--config and BLOCK both"),
    (["solve", "-", "--config", "{cfg}", "--control", "-"], "BLOCK and --control both"),
    (["solve", "{block}", "--config", "-", "--control", "-"], "--config and --control both"),
    (["solve", "-", "--config", "-", "--control", "-"], "--config and BLOCK and --control all"),
    (["adjust", "-", "--config", "{cfg}", "--control", "-"], "BLOCK and --control both"),
    (["predict", "block", "-", "--config", "-"], "--config and BLOCK both"),
    (["predict", "resection", "--image-points", "-", "--focal-length", "152", "--height",
      "1520", "--config", "-"], "--config and --image-points both"),
    (["form", "m.csv", "--strips", "-", "--centres", "-", "-o", "o.csv"],
     "--strips and --centres both"),
])
def test_two_inputs_from_stdin_are_refused(work, args, names):
    """'-' for two inputs (R14: "must be a mapping" or "file is empty", as the first read all
    of stdin): exit 2 "only one input can come from stdin", naming both, before any work."""
    args = [a.format(cfg=work / "postcal.yaml", block=work / "block.csv") for a in args]
    r = run(*args, input=(STRIP / "block.csv").read_bytes())
    assert r.exit_code == 2, r.output
    assert f"postcal: error: {names} name standard input ('-'): only one input can come from " \
           "stdin" in r.output, r.output
    assert "Traceback" not in r.output
