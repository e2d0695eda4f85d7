"""Fault injection: every output of every command written onto /dev/full, under a
file-size limit (RLIMIT_FSIZE, SIGXFSZ ignored) and into a closed pipe.  Each time: the exit
status of docs/cli.md (1: the output could not be written), a message and no traceback, and the
files that were there before intact (old contents, no temporaries)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from postcal.cli import main

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
CONTROL = "point,x,y,z,sx,sy,sz\nT000_-01,0.58,-900.05,-0.03,0.05,0.05,0.05\n" \
          "T000_+01,0.32,899.76,0.36,0.05,0.05,0.05\nT009_+00,8281.7,-0.2,0.3,0.05,0.05,0.05\n"
OLD = b"an earlier file\n"
pytestmark = pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """The inputs of every command: a strip block with control, image points, a report.json,
    a small sim.yaml and the measurements of a small photo block for form."""
    from ..formation.test_form import _files, _simulated, _spec

    d = tmp_path_factory.mktemp("inputs")
    for name in ("block.csv", "postcal.yaml"):
        shutil.copy(SAMPLES / "strip" / name, d / name)
    (d / "control.csv").write_text(CONTROL)
    shutil.copy(SAMPLES / "photo" / "image_points.csv", d / "image_points.csv")
    sim = (SAMPLES / "photo" / "sim.yaml").read_text()
    (d / "sim.yaml").write_text(sim.replace("strips: 4", "strips: 2").replace("photos: 16",
                                                                              "photos: 6"))
    r = run("solve", d / "block.csv", "--config", d / "postcal.yaml", "--report", d / "r.json")
    assert r.exit_code == 0, r.output
    (d / "form").mkdir()
    spec = _spec(0.0, False)
    simulated, lay, meas, _ = _simulated(spec)
    _files(d / "form", spec, simulated, lay, meas)
    return d


def commands(i: Path, o: Path) -> dict[str, tuple[list[str], dict[str, str]]]:
    """command -> (arguments without the outputs, option -> output path in ``o``)."""
    block, cfg, ctrl = str(i / "block.csv"), str(i / "postcal.yaml"), str(i / "control.csv")
    f = i / "form"
    return {
        "solve": (["solve", block, "--config", cfg, "--control", ctrl],
                  {"-o": f"{o}/c.csv", "--report": f"{o}/r.json", "--points": f"{o}/p.csv"}),
        "adjust": (["adjust", block, "--config", cfg, "--control", ctrl],
                   {"-o": f"{o}/a.csv", "--points": f"{o}/p.csv", "--report": f"{o}/r.json"}),
        "form": (["form", str(f / "measurements.csv"), "--camera", str(f / "camera.yaml"),
                  "--centres", str(f / "centres.csv")],
                 {"-o": f"{o}/b.csv", "--models": f"{o}/m.csv", "--residuals": f"{o}/v.csv",
                  "--report": f"{o}/f.json"}),
        "predict": (["predict", "polynomial", "--degree", "3", "--image-points",
                     str(i / "image_points.csv"), "--unmodelled", "xy3,x2y2"],
                    {"--json": f"{o}/q.json"}),
        "simulate": (["simulate", "--config", str(i / "sim.yaml")], {"--out": f"{o}/sim"}),
        "report": (["report", str(i / "r.json")], {"--out": f"{o}/figs"}),
        "batch": (["batch", str(i / "block.csv"), "--config", cfg, "--jobs", "1"],
                  {"--out": f"{o}/batch"}),
    }


FILE_OUTPUTS = [(c, opt) for c, opts in (("solve", ("-o", "--report", "--points")),
                                         ("adjust", ("-o", "--points", "--report")),
                                         ("form", ("-o", "--models", "--residuals", "--report")),
                                         ("predict", ("--json",))) for opt in opts]


def _earlier(outputs: dict[str, str]) -> None:
    """Every output exists with old contents (replaced only by a complete new one: --force)."""
    for path in outputs.values():
        p = Path(path)
        if p.suffix:  # a file
            p.write_bytes(OLD)
        else:  # a folder output: an earlier file in it
            p.mkdir()
            (p / "report.html").write_bytes(OLD)


def _intact(o: Path, skip: str | None = None) -> None:
    for p in sorted(o.rglob("*")):
        assert not p.name.startswith("."), f"a temporary is left: {p}"
        if p.is_file() and str(p) != skip:
            assert p.read_bytes() == OLD, f"{p} changed"


@pytest.mark.parametrize("command, option", FILE_OUTPUTS, ids=[f"{c}{o}" for c, o in FILE_OUTPUTS])
def test_onto_a_full_device(inputs, tmp_path, command, option):
    """One output onto /dev/full, the others existing files: exit 1, they keep their contents."""
    args, outputs = commands(inputs, tmp_path)[command]
    _earlier(outputs)
    outputs[option] = "/dev/full"
    r = run(*args, *[a for kv in outputs.items() for a in kv], "--force")
    assert r.exit_code == 1, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert "/dev/full: cannot write: no space left on the device" in r.output, r.output
    _intact(tmp_path)


LIMITED = """
import json, resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the limit as EFBIG, not as a killed process
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), int(sys.argv[1])))
from click.testing import CliRunner
from postcal.cli import main
for args in json.loads(sys.argv[2]):
    r = CliRunner().invoke(main, args)
    print(json.dumps({"args": args, "code": r.exit_code, "output": r.output,
                      "exception": None if r.exception is None or isinstance(r.exception,
                                                                          SystemExit)
                      else repr(r.exception)}), flush=True)
"""


def test_under_a_file_size_limit(inputs, tmp_path):
    """Every command with every output under a file-size limit of 2,000 bytes (as a full
    quota): exit 1 naming the limit; batch: its blocks fail (exit 1) and summary.csv, which
    fits, is written.  The earlier files keep their contents."""
    cases = []
    for command in commands(inputs, tmp_path):
        folder = tmp_path / command
        folder.mkdir()
        args, outputs = commands(inputs, folder)[command]
        _earlier(outputs)
        cases.append([*args, *[a for kv in outputs.items() for a in kv], "--force"])
    p = subprocess.run([sys.executable, "-c", LIMITED, "2000", json.dumps(cases)],
                       capture_output=True, timeout=900)
    assert p.returncode == 0, p.stderr.decode()
    results = [json.loads(line) for line in p.stdout.decode().splitlines()]
    assert len(results) == len(cases)
    for res in results:
        command = res["args"][0]
        assert res["exception"] is None, res
        assert res["code"] == 1, res
        if command == "batch":
            summary = (tmp_path / command / "batch" / "summary.csv").read_text()
            assert "failed" in summary and "file-size limit" in summary, summary
            _intact(tmp_path / command, skip=str(tmp_path / command / "batch" / "summary.csv"))
        else:
            assert "cannot write: the file would exceed the file-size limit" in res["output"], res
            _intact(tmp_path / command)


PIPED = [("solve", "-o"), ("solve", "--report"), ("solve", None), ("adjust", "-o"),
         ("adjust", "--report"), ("adjust", None), ("form", None), ("predict", "--json"),
         ("predict", None), ("simulate", None), ("report", None), ("batch", None)]


@pytest.mark.parametrize("command, option", PIPED,
                         ids=[f"{c}{o or '-summary'}" for c, o in PIPED])
def test_into_a_closed_pipe(inputs, tmp_path, command, option):
    """An output ('-') or the summary into a pipe whose reader is gone before the first byte:
    exit 1 with one message; the files of the run are written or not, but never cut, and the
    earlier ones are intact when a pipe output fails (it is written first)."""
    args, outputs = commands(inputs, tmp_path)[command]
    if option is not None:
        _earlier(outputs)
        outputs[option] = "-"
    argv = [*args, *[a for kv in outputs.items() for a in kv], "--force"]
    err = tmp_path.parent / f"{tmp_path.name}.stderr"
    with open(err, "wb") as e:
        p = subprocess.Popen([sys.executable, "-c", "from postcal.cli import main; main()", *argv],
                             stdout=subprocess.PIPE, stderr=e, cwd=tmp_path)
        p.stdout.close()
        code = p.wait(timeout=600)
    text = err.read_text()
    assert code == 1, text
    assert "Traceback" not in text and "Exception ignored" not in text, text
    assert len([ln for ln in text.splitlines() if "closed the pipe" in ln]) == 1, text
    if option is not None:
        _intact(tmp_path)
    else:
        for p_ in tmp_path.rglob("*"):
            assert not p_.name.startswith("."), f"a temporary is left: {p_}"


def _without(fd: int, argv: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """The command line run in a process started without file descriptor ``fd`` (``<&-`` or
    ``>&-``); its stderr."""
    import os

    def close() -> None:
        os.close(fd)

    return subprocess.run([sys.executable, "-c", "from postcal.cli import main; main()", *argv],
                          stdin=None if fd == 0 else subprocess.DEVNULL,
                          stdout=None if fd == 1 else subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True, cwd=cwd, preexec_fn=close,
                          timeout=600)


@pytest.mark.parametrize("argv", [["-q", "solve", "-", "--config", "postcal.yaml"],
                                  ["-q", "solve", "block.csv", "--config", "-"]])
def test_a_closed_stdin_is_an_input_error(inputs, argv):
    r = _without(0, argv, inputs)
    assert r.returncode == 2, r.stderr
    assert "standard input is closed" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_closed_stdout_fails_what_prints_and_nothing_else(inputs, tmp_path):
    """Files written with -q: exit 0; the summary, the help or -o -: exit 1 saying so; never
    a traceback."""
    base = ["solve", str(inputs / "block.csv"), "--config", str(inputs / "postcal.yaml")]
    r = _without(1, ["-q", *base, "-o", str(tmp_path / "c.csv"), "--report",
                     str(tmp_path / "c.json")], tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "c.csv").stat().st_size > 0 and (tmp_path / "c.json").stat().st_size > 0
    for argv in (base, ["--help"], ["-q", *base, "-o", "-"]):
        r = _without(1, argv, tmp_path)
        assert r.returncode == 1, (argv, r.stderr)
        assert "standard output is closed" in r.stderr and "Traceback" not in r.stderr, r.stderr
