"""Fuzz test: mutants of every input type of every command through the CLI
in-process: blocks, controls and configurations (solve, adjust), sim.yaml (simulate), report.json
(report), predict point files (predict polynomial, resection), the camera file, measurement CSV,
centres and COLMAP text files (form), and the reconstructions of form's other readers: COLMAP
binary, OpenSfM, Bundler, OpenMVG.

Every mutant must end with exit 0, 2 (a message about the input) or 1 (a stated computational
reason), never a traceback; a failed run writes no output and no temporary; the inputs are
byte-identical afterwards.  Hypothesis is seeded and derandomized: the same mutants every run.
"""

from __future__ import annotations

import collections
import copy
import functools
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
import pandas as pd
import pytest
import yaml
from click.testing import CliRunner
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from postcal.cli import main

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
BLOCK = (SAMPLES / "strip" / "block.csv").read_bytes()
# image_sd 0: no variance-component iterations, a rigorous solve in a fifth of the time
CONFIG = (SAMPLES / "strip" / "postcal.yaml").read_bytes().replace(
    b"camera:\n", b"camera:\n  image_sd: 0\n", 1)
CONTROL = (b"point,x,y,z,sx,sy,sz\n"
           b"T000_-01,0.58,-900.05,-0.03,0.05,0.05,0.05\n"
           b"T000_+01,0.32,899.76,0.36,0.05,0.05,0.05\n"
           b"T009_+00,8281.7,-0.2,0.3,,,0.05\n"
           b"T005_+00,4600.0,0.1,0.2,0.05,0.05,0.05\n")
N_MUTANTS = int(os.environ.get("POSTCAL_FUZZ_EXAMPLES", "600"))  # more on demand
OUTCOMES: collections.Counter = collections.Counter()
STARTED: list[float] = []  # wall clock and CPU time of this process when the first mutant ran

NUMBERS = ["0", "-0", "1e-300", "-1e-300", "1e-9", "1e12", "-1e12", "1e99", "1e100", "9e307",
           "1e309", "-1e309", "nan", "NaN", "inf", "-inf", "", " ", "abc", "1,5", "0x10", "1e",
           "--1", "+5", "3.0", "1e7", "-5e7", "123456.789", "2147483648", "\"1\"", "'", "\u00e9"]
CONFIG_VALUES = ["0", "-1", "1e-300", "1e300", "1e-9", ".nan", ".inf", "-.inf", "3.0", "5", "4",
                 "true", "null", "~", "abc", "[1, 2]", "{a: 1}", "''", "1e-8", "152", "0.5",
                 "-152", "1000000", "&a 1", "*a", "[", "auto", "all", "phi1,kappa1"]
CONFIG_KEYS = ["camera.focal_length", "p_field.rows", "p_field.x_node", "p_field.y_node",
               "estimation.pairs", "estimation.params", "estimation.sd_xy", "estimation.sd_z",
               "estimation.rank_tolerance", "estimation.alpha", "estimation.snooping_alpha",
               "estimation.robust", "estimation.snooping", "camera.image_sd", "model.sd_xy", "model.sd_z",
               "estimation.correlation_warning", "estimation.block_from",
               "estimation.correct_with", "adjustment.sd_xy", "adjustment.sd_z",
               "adjustment.control_sd_xy", "adjustment.max_iterations", "adjustment.tolerance",
               "model.y_convention", "display.angle_unit", "camera.nonsense", "nonsense.key"]

# 2,350 mutants, about a minute and a half: run by `make test-slow` and CI, not by `make test`


def _rows(data: bytes) -> list[list[str]]:
    return [line.split(",") for line in data.decode().splitlines()]


def _join(rows: list[list[str]]) -> bytes:
    return ("\n".join(",".join(r) for r in rows) + "\n").encode("utf-8", "surrogateescape")


@st.composite
def csv_mutant(draw, data: bytes) -> bytes:
    """A CSV file with one or a few mutations of cells, rows, columns or bytes."""
    rows = _rows(data)
    for _ in range(draw(st.integers(1, 3))):
        n, width = len(rows), len(rows[0])
        kind = draw(st.sampled_from(["cell", "cell", "cell", "offset", "drop_row", "dup_row",
                                     "swap_rows", "drop_col", "extra_col", "blank", "model_same",
                                     "bytes", "truncate", "crlf", "bom", "header", "id",
                                     "image_sd"]))
        r = draw(st.integers(1, n - 1)) if n > 1 else 0
        c = draw(st.integers(0, width - 1))
        if kind == "cell" and c < len(rows[r]):
            rows[r][c] = draw(st.sampled_from(NUMBERS))
        elif kind == "offset" and width > 6 and len(rows[r]) > 6:
            c = draw(st.integers(4, 6)) if "kind" in rows[0] else draw(st.integers(1, 3))
            try:
                v = float(rows[r][c])
            except ValueError:
                continue
            rows[r][c] = repr(v + draw(st.sampled_from([1e2, 1e4, -1e4, 1e5, 1e6, -1e7, 5e7])))
        elif kind == "drop_row" and n > 2:
            del rows[r]
        elif kind == "dup_row":
            rows.insert(r, list(rows[r]))
        elif kind == "swap_rows" and n > 2:
            r2 = draw(st.integers(1, n - 1))
            rows[r], rows[r2] = rows[r2], rows[r]
        elif kind == "drop_col":
            for row in rows:
                if c < len(row):
                    del row[c]
        elif kind == "extra_col":
            for i, row in enumerate(rows):
                row.append("extra" if i == 0 else draw(st.sampled_from(NUMBERS)))
        elif kind == "blank":
            rows.insert(r, [""])
        elif kind == "model_same" and "model" in rows[0] and "kind" in rows[0]:
            mi, ki = rows[0].index("model"), rows[0].index("kind")
            model = rows[r][mi] if mi < len(rows[r]) else ""
            for row in rows[1:]:
                if len(row) == width and row[mi] == model and row[ki] != "pc":
                    row[4:7] = ["100.0", "200.0", "3.0"]
        elif kind == "bytes":
            raw = bytearray(_join(rows))
            pos = draw(st.integers(0, len(raw) - 1))
            raw[pos:pos + 1] = draw(st.sampled_from([b"\xff", b"\x00", b"\r", b"\n", b'"', b";",
                                                     b"\xe9", b"", b",,"]))
            return bytes(raw)
        elif kind == "truncate":
            raw = _join(rows)
            return raw[:draw(st.integers(0, len(raw)))]
        elif kind == "crlf":
            return _join(rows).replace(b"\n", draw(st.sampled_from([b"\r\n", b"\r"])))
        elif kind == "bom":
            return b"\xef\xbb\xbf" + _join(rows)
        elif kind == "header":
            rows[0][c] = draw(st.sampled_from(["X", "x", "point", "", "sx", "kind", "strip "]))
        elif kind == "image_sd" and "strip" in rows[0] and "image_sd" not in rows[0]:
            # the column of postcal form: valid cells, one (or all) drawn from NUMBERS
            odd, every = draw(st.sampled_from(NUMBERS)), draw(st.booleans())
            for i, row in enumerate(rows):
                row.append("image_sd" if i == 0 else odd if every or i == r else "0.004")
        elif kind == "id" and c < len(rows[r]):
            rows[r][c] = draw(st.sampled_from(["", " ", "S1", "S2", "S1M01", "T000_+00", "pc",
                                               "control", "check", "tie"]))
    return _join(rows)


@st.composite
def config_mutant(draw) -> bytes:
    """postcal.yaml with keys set to odd values, unknown keys, duplicates or broken syntax."""
    sections = {sec: {k: str(v) for k, v in keys.items()}
                for sec, keys in yaml.safe_load(CONFIG).items()}
    tail = ""
    for _ in range(draw(st.integers(1, 3))):
        how = draw(st.sampled_from(["set", "set", "set", "dup", "garbage"]))
        if how == "garbage":
            tail += draw(st.sampled_from(["\n: :", "\n\t- x", "\ncamera: [", "\n%YAML 9",
                                          "\nx: &a [1]\ny: *a", "\n" + "[" * 200]))
            continue
        sec, name = draw(st.sampled_from(CONFIG_KEYS)).split(".")
        value = draw(st.sampled_from(CONFIG_VALUES))
        if how == "dup":
            tail += f"\n{sec}:\n  {name}: {value}\n"
        else:
            sections.setdefault(sec, {})[name] = value
    text = "".join(f"{sec}:\n" + "".join(f"  {k}: {v}\n" for k, v in keys.items())
                   for sec, keys in sections.items())
    return (text + tail).encode("utf-8")


COMMANDS = ["solve", "solve", "rigorous", "adjust"]  # the rigorous solve is the slowest


class Mutant(tuple):
    """(command, block, control, config) with a short repr: the command and the changed lines."""

    def __repr__(self) -> str:
        parts = [self[0]]
        for name, new, old in zip(("block", "control", "config"), self[1:], (BLOCK, CONTROL, CONFIG)):
            if new != old:
                a, b = old.splitlines(), new.splitlines()
                diff = [f"{i + 1}: {b[i]!r}" for i in range(len(b)) if i >= len(a) or a[i] != b[i]]
                parts.append(f"{name} ({len(a)} -> {len(b)} lines) " + "; ".join(diff[:4]))
        return "Mutant(" + " | ".join(parts) + ")"


@st.composite
def case(draw) -> Mutant:
    target = draw(st.sampled_from(["block", "block", "control", "config", "config"]))
    block = draw(csv_mutant(BLOCK)) if target == "block" else BLOCK
    control = draw(csv_mutant(CONTROL)) if target == "control" else CONTROL
    config = draw(config_mutant()) if target == "config" else CONFIG
    command = draw(st.sampled_from(COMMANDS))
    return Mutant((command, block, control, config))


def _args(command: str, d: Path) -> list[str]:
    common = [str(d / "block.csv")]
    if command == "solve":
        return ["solve", *common, "--method", "direct", "--config", str(d / "postcal.yaml"), "-o",
                str(d / "o.csv"), "--report", str(d / "r.json")]
    if command == "rigorous":
        return ["solve", *common, "--config", str(d / "postcal.yaml"), "--method", "rigorous",
                "--control", str(d / "control.csv"), "-o", str(d / "o.csv"), "--report",
                str(d / "r.json"), "--points", str(d / "p.csv")]
    return ["adjust", *common, "--config", str(d / "postcal.yaml"), "--control",
            str(d / "control.csv"), "-o", str(d / "o.csv"), "--report", str(d / "r.json"),
            "--points", str(d / "p.csv")]


@seed(20261215)
@settings(max_examples=N_MUTANTS, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck), print_blob=True)
@given(case())
def test_mutants_never_crash_and_never_lose_data(mutant):
    _started()
    command, block, control, config = mutant
    d = Path(tempfile.mkdtemp(prefix="postcal-fuzz-"))
    try:
        inputs = {"block.csv": block, "control.csv": control, "postcal.yaml": config}
        for name, data in inputs.items():
            (d / name).write_bytes(data)
        r = invoke(_args(command, d))
        crashed = r.exception is not None and not isinstance(r.exception, SystemExit)
        assert not crashed, f"traceback: {r.exception!r}\n{r.output}"
        assert r.exit_code in (0, 1, 2), r.output
        assert "Traceback" not in r.output, r.output
        if r.exit_code:
            assert any(line.startswith("postcal: ") for line in r.output.splitlines()), r.output
            assert "numerically" not in r.output, r.output  # the last-resort guard was needed
        for name, data in inputs.items():
            assert (d / name).read_bytes() == data, f"{name} changed"
        outputs = {p.name for p in d.iterdir()} - set(inputs)
        if r.exit_code:
            assert not outputs, f"failed run left {outputs}: {r.output}"
        else:
            assert outputs == {"o.csv", "r.json"} | ({"p.csv"} if command != "solve" else set())
            _finite_csv(d / "o.csv")  # no NaN or inf written
            _strict_json((d / "r.json").read_bytes())
            if command != "solve":
                _finite_csv(d / "p.csv")
        OUTCOMES[(command, r.exit_code)] += 1
    finally:
        shutil.rmtree(d, ignore_errors=True)


SIM_BASE = {"flight": {"strips": 2, "photos": 4}, "points": {"rows": 3}, "seed": 5}
SIM_KEYS = ["flight.strips", "flight.photos", "flight.focal_length", "flight.format",
            "flight.height", "flight.forward_overlap", "flight.side_overlap", "flight.azimuth",
            "flight.alternate", "flight.attitude_sd", "flight.position_sd", "flight.origin",
            "points.rows", "points.pass_points", "points.relief", "points.control",
            "points.control_every", "points.height_only", "points.check_every", "errors.noise",
            "errors.blunder_share", "errors.blunder_size", "errors.p", "errors.v", "errors.radial",
            "errors.affine_scale", "errors.affine_shear", "formation.y_convention",
            "formation.model_sd_xy", "formation.model_sd_z", "formation.control_sd",
            "formation.ro_bias", "flight.nonsense", "seed"]
SIM_VALUES = CONFIG_VALUES + ["1", "2", "0.6", "0.3", "1e5", "100000", "0.0001", "1e4", "-1e-300",
                              "[1, 2, 3]", "[[1, 2, 3], [1, 2, 3], [1, 2, 3]]", "[[1, 2], [3]]",
                              "[500000, 5200000, 400]", "[1e300, 0, 0]", "ends", "perimeter",
                              "[1, 2, 3, 4, 5]", "[1e9, 0, 0, 0, 0]", "mean"]


@st.composite
def sim_mutant(draw) -> str:
    sections = {k: dict(v) if isinstance(v, dict) else v for k, v in SIM_BASE.items()}
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(SIM_KEYS))
        value = draw(st.sampled_from(SIM_VALUES))
        if key == "seed":
            sections["seed"] = value
        else:
            sec, name = key.split(".")
            sections.setdefault(sec, {})[name] = value
    return "".join(f"{sec}: {keys}\n" if not isinstance(keys, dict) else
                   f"{sec}:\n" + "".join(f"  {k}: {v}\n" for k, v in keys.items())
                   for sec, keys in sections.items())


@seed(20261216)
@settings(max_examples=N_MUTANTS // 4, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck), print_blob=True)
@given(sim_mutant())
def test_sim_yaml_mutants_never_crash(text):
    _started()
    d = Path(tempfile.mkdtemp(prefix="postcal-fuzz-"))
    try:
        (d / "sim.yaml").write_text(text)
        r = invoke(["simulate", "--config", str(d / "sim.yaml"), "--out", str(d / "out")])
        crashed = r.exception is not None and not isinstance(r.exception, SystemExit)
        assert not crashed, f"traceback: {r.exception!r}\n{r.output}"
        assert r.exit_code in (0, 1, 2) and "Traceback" not in r.output, r.output
        assert (d / "sim.yaml").read_text() == text
        if r.exit_code:
            assert any(line.startswith("postcal: ") for line in r.output.splitlines()), r.output
            assert "numerically" not in r.output, r.output
            assert not (d / "out").exists(), r.output
        OUTCOMES[("simulate", r.exit_code)] += 1
    finally:
        shutil.rmtree(d, ignore_errors=True)


# --- every other input type ------------------------------------------------------------------
# report.json (postcal report), predict point files (predict polynomial, resection), the camera
# file, measurement CSV and centres of postcal form, and the three files of a COLMAP model.  The
# counts are shares of POSTCAL_FUZZ_EXAMPLES (default 600: 2,350 mutants in all with the above).


HANG_SECONDS = 60  # one mutant that runs longer has hung (they take a fraction of a second)


class Hang(Exception):
    """Raised in a mutant's run by the alarm of :func:`invoke`."""


def invoke(args: list[str], **kwargs: Any) -> Any:
    """``CliRunner().invoke(main, args)`` under an alarm: a hang is a failure, not a stuck CI."""
    import signal

    def alarm(signum: int, frame: Any) -> None:
        raise Hang(f"no result after {HANG_SECONDS} s: {args}")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(HANG_SECONDS)
    try:
        r = CliRunner().invoke(main, args, **kwargs)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    assert not isinstance(r.exception, Hang), str(r.exception)
    return r


def _strict_json(data: bytes) -> Any:
    """JSON as postcal must write it: no NaN, no Infinity (they are not JSON)."""
    def refuse(name: str) -> Any:
        raise AssertionError(f"{name} written into JSON")

    return json.loads(data, parse_constant=refuse)


def _finite_csv(path: Path, columns: tuple[str, ...] = ("x", "y", "z", "dx", "dy", "dz")) -> None:
    """The numeric columns of a written CSV hold finite numbers (no nan, inf, empty cell)."""
    table = pd.read_csv(path, dtype=str, keep_default_na=False)
    for c in columns:
        if c in table:
            values = pd.to_numeric(table[c], errors="coerce").to_numpy(dtype=float)
            assert np.isfinite(values).all(), f"{path.name}: column {c} not finite"


def _check_run(r, d: Path, inputs: dict[str, bytes], outputs: set[str], key: str) -> None:
    """The assertions of every mutant: exit 0/1/2 without a traceback and with a message, the
    inputs byte-identical, no output after a failure, every output after a success."""
    crashed = r.exception is not None and not isinstance(r.exception, SystemExit)
    assert not crashed, f"traceback: {r.exception!r}\n{r.output}"
    assert r.exit_code in (0, 1, 2) and "Traceback" not in r.output, r.output
    if r.exit_code:
        assert any(line.startswith("postcal: ") for line in r.output.splitlines()), r.output
        assert "numerically" not in r.output, r.output
    for name, data in inputs.items():
        p = d / name
        if p.is_file():
            assert p.read_bytes() == data, f"{name} changed"
        else:
            for f in p.iterdir():
                assert f.read_bytes() == data[f.name], f"{name}/{f.name} changed"
    written = {p.name for p in d.iterdir()} - set(inputs)
    if r.exit_code:
        assert not written, f"failed run left {written}: {r.output}"
    else:
        assert written == outputs, (written, r.output)
    OUTCOMES[(key, r.exit_code)] += 1


def _workdir(files: dict[str, Any]) -> Path:
    d = Path(tempfile.mkdtemp(prefix="postcal-fuzz-"))
    for name, data in files.items():
        if isinstance(data, dict):  # a folder
            (d / name).mkdir()
            for sub, content in data.items():
                (d / name / sub).write_bytes(content)
        else:
            (d / name).write_bytes(data)
    return d


def _started() -> None:
    if not STARTED:
        STARTED.extend((time.perf_counter(), time.process_time()))


# report.json ------------------------------------------------------------------------------------

@functools.cache
def _report() -> dict[str, Any]:
    d = Path(tempfile.mkdtemp(prefix="postcal-fuzz-"))
    try:
        r = CliRunner().invoke(main, ["-q", "solve", str(SAMPLES / "strip" / "block.csv"),
                                      "--config", str(SAMPLES / "strip" / "postcal.yaml"),
                                      "--report", str(d / "r.json")])
        assert r.exit_code == 0, r.output
        report: dict[str, Any] = json.loads((d / "r.json").read_text())
        return report
    finally:
        shutil.rmtree(d, ignore_errors=True)


def _json_paths(v: Any, p: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [p]
    if isinstance(v, dict):
        for k, x in v.items():
            out += _json_paths(x, (*p, k))
    elif isinstance(v, list):
        for i, x in enumerate(v[:2]):
            out += _json_paths(x, (*p, i))
    return out


JSON_VALUES = [None, True, False, 0, -1, 1.5, -1e300, 1e308, "x", "", [], {}, [1, 2], {"a": 1},
               [[1], [1, 2]], [None], ["a", 1], 2 ** 70]
# the nominal model of the deformation figure (R09, R10): numbers from 0 to beyond its limits
GEOMETRY_FIELDS = ["base", "height", "focal_length", "x_node", "y_nodes"]
GEOMETRY_NUMBERS = [0, 0.0, -0.0, 1e-300, 1e-9, 1e-6, 0.001, 1.0, 152.0, 900.0, -1520.0, 1e5,
                    1e7, 1.1e7, 1e99, -1.0, -1e-9]
GEOMETRY_LISTS = [[], [0.0], [90.0, 0.0, -90.0], [0.0, 0.0, 0.0], [1e-300, 0.0, -1e-300],
                  [1e5, 0.0, -1e5], [1e6, 0.0, -1e6], [90.0, 45.0, 0.0, -45.0, -90.0],
                  [90.0, 0.0, -90.0, 5.0, 6.0, 7.0], [90.0, "x", -90.0], [[90.0], 0.0, -90.0]]


@st.composite
def report_mutant(draw) -> bytes:
    """A report.json with fields dropped, retyped, added, lists cut or made ragged, nested
    deeply, or its text damaged."""
    doc = copy.deepcopy(_report())
    paths = _json_paths(doc)[1:]
    for _ in range(draw(st.integers(1, 3))):
        how = draw(st.sampled_from(["drop", "set", "set", "set", "add", "cut", "ragged", "deep",
                                    "text", "nan", "geometry", "geometry"]))
        if how == "geometry":
            doc["figures"]["geometry"][draw(st.sampled_from(GEOMETRY_FIELDS))] = draw(
                st.sampled_from(GEOMETRY_NUMBERS + GEOMETRY_LISTS))
            continue
        path = draw(st.sampled_from(paths))
        parent = doc
        try:
            for k in path[:-1]:
                parent = parent[k]
            here = parent[path[-1]]
        except (KeyError, IndexError, TypeError):
            continue
        if how == "drop" and isinstance(parent, dict):
            del parent[path[-1]]
        elif how == "set":
            parent[path[-1]] = draw(st.sampled_from(JSON_VALUES))
        elif how == "add" and isinstance(here, dict):
            here[draw(st.sampled_from(["extra", "value", "S9", "phi1"]))] = draw(
                st.sampled_from(JSON_VALUES))
        elif how == "cut" and isinstance(here, list) and here:
            del here[draw(st.integers(0, len(here) - 1)):]
        elif how == "ragged" and isinstance(here, list) and here:
            here.append(here[0] + [0.0] if isinstance(here[0], list) else [here[0]])
        elif how == "deep":
            parent[path[-1]] = json.loads("[" * 200 + "]" * 200)
    text = json.dumps(doc).encode()
    if how == "text":
        pos = draw(st.integers(0, len(text) - 1))
        text = text[:pos] + draw(st.sampled_from([b"", b"\xff", b"\x00", b"}", b"[", b",",
                                                   b'"', b"\x1a"])) + text[pos + 1:]
    elif how == "nan":
        text = text.replace(b"0.", draw(st.sampled_from([b"NaN", b"Infinity", b"-Infinity"])) + b"0.", 1)
    return text


def _no_drawing(report: dict[str, Any], out_dir: Any, per_strip: Any = None,
                progress: Any = None) -> list[Any]:
    """figures.render without matplotlib: drawing is seconds a figure; the figures' data are
    checked by load_report, the page (every section of the summary) is still written."""
    return []


@seed(20261224)
@settings(max_examples=N_MUTANTS, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck), print_blob=True)
@given(report_mutant())
def test_report_mutants_never_crash(text):
    _started()
    d = _workdir({"r.json": text})
    try:
        with mock.patch("postcal.report.figures.render", _no_drawing), \
                mock.patch("postcal.report.figures.require_matplotlib", lambda: None), \
                mock.patch("postcal.cli.report.require_matplotlib", lambda: None):
            r = invoke(["report", str(d / "r.json"), "--out", str(d / "fig")])
        _check_run(r, d, {"r.json": text}, {"fig"}, "report")
        if r.exit_code == 0:
            assert (d / "fig" / "report.html").is_file()
            _deformation_is_finite(d / "r.json")
    finally:
        shutil.rmtree(d, ignore_errors=True)


def _deformation_is_finite(path: Path) -> Any:
    """The data of the deformation figure of an accepted report: finite, without a warning."""
    import warnings

    from postcal.io.reportfile import load_report
    from postcal.report.figure_data import deformation_field

    report = load_report(str(path))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # an overflow, a division by zero
        X, Y, d, b = deformation_field(report)
    assert np.isfinite(X).all() and np.isfinite(Y).all() and np.isfinite(d).all() and b > 0
    return report


@st.composite
def geometry_mutant(draw) -> bytes:
    """A report whose figures.geometry has one to three fields set to odd values."""
    doc = copy.deepcopy(_report())
    for _ in range(draw(st.integers(1, 3))):
        doc["figures"]["geometry"][draw(st.sampled_from(GEOMETRY_FIELDS))] = draw(
            st.sampled_from(GEOMETRY_NUMBERS + GEOMETRY_LISTS))
    return json.dumps(doc).encode()


@seed(20261225)
@settings(max_examples=max(N_MUTANTS // 12, 10), derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck), print_blob=True)
@given(geometry_mutant())
def test_geometry_mutants_are_refused_or_drawn(text):
    """The deformation figure drawn with matplotlib (R09: a ValueError from the figure
    worker) for every geometry that load_report accepts; the others exit 2 naming the field."""
    pytest.importorskip("matplotlib")
    import matplotlib.pyplot as plt

    from postcal.errors import InputError
    from postcal.report import plots

    d = _workdir({"r.json": text})
    try:
        try:
            report = _deformation_is_finite(d / "r.json")
        except InputError as exc:
            assert "$.figures.geometry" in str(exc), exc
            return
        fig, values = plots.deformation(report)
        plt.close(fig)
        flat = [*(v for v in values.values() if not isinstance(v, dict)),
                *values["survives"].values()]  # the raw panel's and the surviving panel's
        assert len(flat) == 5 and all(np.isfinite(v) for v in flat), values
    finally:
        shutil.rmtree(d, ignore_errors=True)


# predict point files ----------------------------------------------------------------------------

POINTS = (SAMPLES / "photo" / "image_points.csv").read_bytes()


@st.composite
def points_case(draw) -> tuple[str, bytes]:
    return draw(st.sampled_from(["polynomial", "resection"])), draw(csv_mutant(POINTS))


@seed(20261225)
@settings(max_examples=N_MUTANTS * 2 // 3, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck), print_blob=True)
@given(points_case())
def test_point_file_mutants_never_crash(case):
    _started()
    command, points = case
    d = _workdir({"points.csv": points})
    try:
        options = (["--degree", "2"] if command == "polynomial" else
                   ["--focal-length", "152", "--height", "1520"])
        r = invoke(["predict", command, "--image-points", str(d / "points.csv"), *options,
                    "--json", str(d / "p.json")])
        _check_run(r, d, {"points.csv": points}, {"p.json"}, f"predict {command}")
        if r.exit_code == 0:
            _strict_json((d / "p.json").read_bytes())
            assert "nan" not in r.output.lower().replace("nanmean", ""), r.output
    finally:
        shutil.rmtree(d, ignore_errors=True)


# postcal form: camera file, measurement CSV, centres, COLMAP ------------------------------------

@functools.cache
def _form_inputs() -> dict[str, Any]:
    """A formed block's inputs: 1 strip of 3 photos (2 models), as CSV and as COLMAP."""
    from ..formation.test_form import _colmap, _files, _simulated, _spec

    spec = _spec(3.0, False, strips=1, photos=3)
    sim, lay, meas, _ = _simulated(spec)
    d = Path(tempfile.mkdtemp(prefix="postcal-fuzz-"))
    try:
        _files(d, spec, sim, lay, meas)
        _colmap(d / "colmap", spec, lay, meas, 0.0, (1.0, np.eye(3), np.zeros(3)))
        out: dict[str, Any] = {n: (d / n).read_bytes() for n in ("measurements.csv", "centres.csv",
                                                                 "camera.yaml")}
        out["colmap"] = {p.name: p.read_bytes() for p in (d / "colmap").iterdir()}
        return out
    finally:
        shutil.rmtree(d, ignore_errors=True)


CAMERA_KEYS = ["focal_length", "principal_point", "radial", "sd", "pixel_size", "nonsense"]
CAMERA_VALUES = CONFIG_VALUES + ["[0.01, -0.02]", "[1e-9]", "[1e300, 0, 0]", "[0, 0, 0, 0]",
                                 "0.003", "0.01", "1e-5", "152.0", "[[1]]", "\"\\x1a\""]


@st.composite
def camera_mutant(draw, base: bytes) -> bytes:
    """A camera file with keys set to odd values, or not a mapping at all."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.sampled_from([b"- 1\n- 2\n", b"0.01\n", b"true\n", b"", b"~\n",
                                     b"[pixel_size: 0.01]\n", b"focal_length: 152\x1a\n"]))
    keys = {k: str(v) for k, v in yaml.safe_load(base).items()}
    for _ in range(draw(st.integers(1, 2))):
        keys[draw(st.sampled_from(CAMERA_KEYS))] = draw(st.sampled_from(CAMERA_VALUES))
    return "".join(f"{k}: {v}\n" for k, v in keys.items()).encode("utf-8")


COLMAP_TOKENS = ["0", "-1", "1", "1e160", "-1e160", "nan", "inf", "abc", "1.5", "",
                 "99999999999999999999", "7" * 5000, "PINHOLE", "OPENCV", "\ufeff#", "#"]


@st.composite
def colmap_mutant(draw, files: dict[str, bytes]) -> dict[str, bytes]:
    """A COLMAP model with a token, a line or bytes of one of its files changed."""
    out = dict(files)
    name = draw(st.sampled_from(sorted(files)))
    lines = files[name].decode().split("\n")
    for _ in range(draw(st.integers(1, 2))):
        how = draw(st.sampled_from(["token", "token", "token", "drop", "dup", "swap", "bytes",
                                    "bom", "comment", "truncate"]))
        i = draw(st.integers(0, max(len(lines) - 2, 0)))
        if how == "token":
            f = lines[i].split(" ")
            f[draw(st.integers(0, len(f) - 1))] = draw(st.sampled_from(COLMAP_TOKENS))
            lines[i] = " ".join(f)
        elif how == "drop" and len(lines) > 2:
            del lines[i]
        elif how == "dup":
            lines.insert(i, lines[i])
        elif how == "swap":
            j = draw(st.integers(0, max(len(lines) - 2, 0)))
            lines[i], lines[j] = lines[j], lines[i]
        elif how == "comment":
            lines[i] = "# " + lines[i]
        elif how in ("bytes", "bom", "truncate"):
            raw = "\n".join(lines).encode("utf-8", "surrogateescape")
            if how == "bom":
                out[name] = b"\xef\xbb\xbf" + raw
            elif how == "truncate":
                out[name] = raw[:draw(st.integers(0, len(raw)))]
            else:
                pos = draw(st.integers(0, len(raw) - 1))
                out[name] = raw[:pos] + draw(st.sampled_from([b"\xff", b"\x00", b"\r", b"\x1a",
                                                              b" ", b"\t"])) + raw[pos + 1:]
            return out
    out[name] = "\n".join(lines).encode("utf-8", "surrogateescape")
    return out


@st.composite
def form_case(draw) -> tuple[str, dict[str, Any]]:
    base = _form_inputs()
    fmt = draw(st.sampled_from(["csv", "colmap"]))
    files: dict[str, Any] = {"camera.yaml": base["camera.yaml"] if fmt == "csv"
                             else b"pixel_size: 0.01\nsd: 0.003\n"}
    if fmt == "csv":
        files |= {"measurements.csv": base["measurements.csv"], "centres.csv": base["centres.csv"]}
        target = draw(st.sampled_from(["measurements.csv", "measurements.csv", "centres.csv",
                                       "camera.yaml"]))
    else:
        files["colmap"] = base["colmap"]
        target = draw(st.sampled_from(["colmap", "colmap", "colmap", "camera.yaml"]))
    if target == "camera.yaml":
        files[target] = draw(camera_mutant(files[target]))
    elif target == "colmap":
        files[target] = draw(colmap_mutant(files[target]))
    else:
        files[target] = draw(csv_mutant(files[target]))
    return fmt, files


@seed(20261226)
@settings(max_examples=N_MUTANTS // 2, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck), print_blob=True)
@given(form_case())
def test_form_input_mutants_never_crash(case):
    _started()
    fmt, files = case
    d = _workdir(files)
    try:
        source = d / ("measurements.csv" if fmt == "csv" else "colmap")
        extra = ["--centres", str(d / "centres.csv")] if fmt == "csv" else ["--placement", "chain"]
        r = invoke(["form", str(source), "--camera", str(d / "camera.yaml"), "-o",
                    str(d / "block.csv"), "--report", str(d / "f.json"), "--no-snooping", *extra])
        _check_run(r, d, files, {"block.csv", "models.csv", "f.json"}, f"form {fmt}")
        if r.exit_code == 0:
            _finite_csv(d / "block.csv")
            _strict_json((d / "f.json").read_bytes())
    finally:
        shutil.rmtree(d, ignore_errors=True)


# postcal form: the reconstructions of COLMAP binary, OpenSfM, Bundler, OpenMVG ----------------

SFM_FORMATS = ("colmap-bin", "opensfm", "bundler", "openmvg")
BINARY_VALUES = [b"\x00" * 8, b"\xff" * 8, (2 ** 32).to_bytes(8, "little"),
                 (2 ** 63).to_bytes(8, "little"), (1).to_bytes(8, "little"),
                 np.float64(np.nan).tobytes(), np.float64(np.inf).tobytes(),
                 np.float64(1e308).tobytes(), np.float64(-0.0).tobytes(), b"\x07\x00\x00\x00"]


@functools.cache
def _sfm_inputs() -> dict[str, dict[str, bytes]]:
    """1 strip of 3 photos (2 models) in each format, radial and decentering distortion."""
    from ..io import sfm_writers as W

    b = W.sim_block([W.SimCamera("1", k=(-0.02, 0.003, 0.0), p=(1e-4, -5e-5))], strips=1,
                    photos=3)
    d = Path(tempfile.mkdtemp(prefix="postcal-fuzz-"))
    try:
        W.write_colmap_binary(b, d / "colmap-bin")
        W.write_opensfm(b, d / "opensfm", W.flight_times(b))
        W.write_bundler(b, d / "bundler")
        W.write_openmvg(b, d / "openmvg")
        return {f: {p.name: p.read_bytes() for p in (d / f).iterdir()} for f in SFM_FORMATS}
    finally:
        shutil.rmtree(d, ignore_errors=True)


@st.composite
def binary_mutant(draw, data: bytes) -> bytes:
    """Bytes overwritten by odd values (counts, ids, NaN), flipped, cut, inserted or appended."""
    raw = bytearray(data)
    for _ in range(draw(st.integers(1, 2))):
        how = draw(st.sampled_from(["value", "value", "flip", "cut", "insert", "append"]))
        pos = draw(st.integers(0, max(len(raw) - 1, 0)))
        if how == "value":
            value = draw(st.sampled_from(BINARY_VALUES))
            raw[pos:pos + len(value)] = value
        elif how == "flip" and raw:
            raw[pos] ^= 1 << draw(st.integers(0, 7))
        elif how == "cut":
            del raw[pos:]
        elif how == "insert":
            raw[pos:pos] = draw(st.sampled_from([b"\x00", b"\xff\xff\xff\xff", b"abc"]))
        else:
            raw += draw(st.sampled_from([b"\x00", b"\x00" * 8, b"\n"]))
    return bytes(raw)


@st.composite
def json_mutant(draw, data: bytes) -> bytes:
    """A JSON document with values retyped, dropped, lists cut, or its text damaged."""
    doc = json.loads(data)
    paths = _json_paths(doc)[1:]
    for _ in range(draw(st.integers(1, 3))):
        how = draw(st.sampled_from(["set", "set", "drop", "cut", "text", "nan"]))
        path = draw(st.sampled_from(paths))
        parent = doc
        try:
            for k in path[:-1]:
                parent = parent[k]
            here = parent[path[-1]]
        except (KeyError, IndexError, TypeError):
            continue
        if how == "set":
            parent[path[-1]] = draw(st.sampled_from(JSON_VALUES + [2 ** 31, 2 ** 32, -2 ** 31,
                                                                   "S1F001.JPG", "1"]))
        elif how == "drop" and isinstance(parent, dict):
            del parent[path[-1]]
        elif how == "cut" and isinstance(here, list) and here:
            del here[draw(st.integers(0, len(here) - 1)):]
    text = json.dumps(doc).encode()
    if how == "text":
        pos = draw(st.integers(0, len(text) - 1))
        text = text[:pos] + draw(st.sampled_from([b"", b"\xff", b"\x00", b"]", b"{", b'"'])) + text[pos + 1:]
    elif how == "nan":
        text = text.replace(b"0.", draw(st.sampled_from([b"NaN", b"Infinity"])) + b"0.", 1)
    return text


@st.composite
def text_mutant(draw, data: bytes, sep: str) -> bytes:
    """A text file with a field (``sep``-separated), a line or bytes changed."""
    lines = data.decode().split("\n")
    for _ in range(draw(st.integers(1, 2))):
        how = draw(st.sampled_from(["field", "field", "field", "drop", "dup", "bytes", "truncate"]))
        i = draw(st.integers(0, max(len(lines) - 2, 0)))
        if how == "field":
            f = lines[i].split(sep)
            f[draw(st.integers(0, len(f) - 1))] = draw(st.sampled_from(COLMAP_TOKENS + ["1e9"]))
            lines[i] = sep.join(f)
        elif how == "drop" and len(lines) > 2:
            del lines[i]
        elif how == "dup":
            lines.insert(i, lines[i])
        else:
            raw = "\n".join(lines).encode("utf-8", "surrogateescape")
            if how == "truncate":
                return raw[:draw(st.integers(0, len(raw)))]
            pos = draw(st.integers(0, len(raw) - 1))
            return raw[:pos] + draw(st.sampled_from([b"\xff", b"\x00", b"\r", b"\t", b" "])) + raw[pos + 1:]
    return "\n".join(lines).encode("utf-8", "surrogateescape")


@st.composite
def sfm_case(draw) -> tuple[str, dict[str, Any]]:
    fmt = draw(st.sampled_from(SFM_FORMATS))
    files = dict(_sfm_inputs()[fmt])
    name = draw(st.sampled_from(sorted(files)))
    if name.endswith(".bin"):
        files[name] = draw(binary_mutant(files[name]))
    elif name.endswith(".json"):
        files[name] = draw(json_mutant(files[name]))
    else:
        files[name] = draw(text_mutant(files[name], "\t" if name == "tracks.csv" else " "))
    return fmt, {"rec": files, "camera.yaml": b"pixel_size: 0.01\nsd: 0.003\n"}


@seed(20261227)
@settings(max_examples=N_MUTANTS // 2, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck), print_blob=True)
@given(sfm_case())
def test_reconstruction_mutants_never_crash(case):
    _started()
    fmt, files = case
    d = _workdir(files)
    try:
        r = invoke(["form", str(d / "rec"), "--format", fmt, "--camera", str(d / "camera.yaml"),
                    "-o", str(d / "block.csv"), "--report", str(d / "f.json"), "--no-snooping",
                    "--placement", "chain"])
        _check_run(r, d, files, {"block.csv", "models.csv", "f.json"}, "form reconstruction")
        if r.exit_code == 0:
            _finite_csv(d / "block.csv")
            _strict_json((d / "f.json").read_bytes())
    finally:
        shutil.rmtree(d, ignore_errors=True)


def test_fuzz_figures():
    """Run after the fuzz test: enough mutants, and a mix of outcomes (the time is printed, not
    asserted: a hang is caught per mutant by HANG_SECONDS, and a CPU-time bound would depend on
    the machine CI runs on)."""
    total = sum(OUTCOMES.values())
    if total == 0:
        pytest.skip("the fuzz test did not run in this session")
    seconds = time.perf_counter() - STARTED[0]
    cpu = time.process_time() - STARTED[1]
    print(f"\nfuzz: {total} mutants in {seconds:.1f} s ({cpu:.1f} s CPU): "
          + ", ".join(f"{c} exit {e}: {n}" for (c, e), n in sorted(OUTCOMES.items())))
    expected = (N_MUTANTS + N_MUTANTS // 4 + N_MUTANTS + N_MUTANTS * 2 // 3 + N_MUTANTS // 2
                + N_MUTANTS // 2)
    assert total >= expected - 150  # (hypothesis may stop early on duplicates): 2,350 by default
    assert len({c for c, _ in OUTCOMES}) == 10  # every command and input type ran
    for command in {c for c, _ in OUTCOMES}:  # every type reaches the computation and the checks
        assert OUTCOMES[(command, 0)] > 0 and OUTCOMES[(command, 2)] > 0, command
