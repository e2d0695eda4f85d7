"""Every input validated before it is trusted (the input side): each case of the
hostile-input campaign reproduced, with the message a user should get (exit status 2, the file,
the line or the JSON path, what to do; never a traceback)."""

from __future__ import annotations

import copy
import io
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import postcal.io.inputcheck
from postcal.cli import main
from postcal.core.block import natural_key
from postcal.io.block import read_block
from postcal.io.reportfile import load_report
from postcal.io.yamlsafe import loads

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
STRIP = SAMPLES / "strip"
BLOCK = (STRIP / "block.csv").read_bytes()
CONFIG = (STRIP / "postcal.yaml").read_bytes()
CONTROL = (b"point,x,y,z,sx,sy,sz\n"
           b"T000_-01,0.58,-900.05,-0.03,0.05,0.05,0.05\n"
           b"T000_+01,0.32,899.76,0.36,0.05,0.05,0.05\n"
           b"T009_+00,8281.7,-0.2,0.3,,,0.05\n"
           b"T005_+00,4600.0,0.1,0.2,0.05,0.05,0.05\n")


def run(*args, input=None):
    return CliRunner().invoke(main, [str(a) for a in args], input=input)


def refused(r, *patterns: str) -> str:
    """Exit 2 with a ``postcal: error:`` message matching every pattern, no traceback."""
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert r.exit_code == 2, r.output
    assert "postcal: error: " in r.output or "Error: " in r.output, r.output
    assert "Traceback" not in r.output and "Warning" not in r.output, r.output
    for p in patterns:
        assert re.search(p, r.output), (p, r.output)
    return r.output


@pytest.fixture
def work(tmp_path):
    (tmp_path / "block.csv").write_bytes(BLOCK)
    (tmp_path / "postcal.yaml").write_bytes(CONFIG)
    (tmp_path / "control.csv").write_bytes(CONTROL)
    return tmp_path


def _solve(d: Path, block: Path | str | None = None, *extra):
    return run("solve", block or d / "block.csv", "--config", d / "postcal.yaml", *extra)


# --- block.csv -----------------------------------------------------------------------------------

def test_a_nul_byte_in_a_block_file_is_refused_with_its_line(work):
    lines = BLOCK.split(b"\n")
    f = lines[9].split(b",")
    lines[9] = b",".join(f[:2] + [f[2] + b"\x00"] + f[3:])  # line 10: a point id with a NUL
    (work / "block.csv").write_bytes(b"\n".join(lines))
    refused(_solve(work, None, "-o", work / "o.csv"), rf"{work / 'block.csv'}: line 10: .*NUL")
    assert not (work / "o.csv").exists()


def _padded(bad: bytes, line: int = 80) -> bytes:
    """samples/strip/block.csv with a text column that brings it to about 130 KB, ``bad`` in
    the point id of line ``line`` (past the first 64 KiB, which were all that was checked)."""
    lines = BLOCK.rstrip(b"\n").split(b"\n")
    rows = [lines[0] + b",note"] + [r + b"," + b"x" * 1500 for r in lines[1:]]
    assert len(rows) > line and sum(map(len, rows[:line - 1])) > 1 << 16
    f = rows[line - 1].split(b",")
    rows[line - 1] = b",".join(f[:2] + [f[2] + bad] + f[3:])
    return b"\n".join(rows) + b"\n"


@pytest.mark.parametrize("bad, what", [(b"\x00", "the data hold NUL bytes"),
                                       (b"\xe9", r"not UTF-8 text \(byte 0xe9\)")])
@pytest.mark.parametrize("stdin", [False, True])
def test_every_byte_is_checked_whatever_the_chunk(work, bad, what, stdin):
    """A NUL byte or a byte that is not UTF-8 on line 80, after the first 64 KiB, of a file
    or of stdin: exit 2 naming line 80 (R04: a NUL from stdin was copied into corrected.csv
    as a point id; R05: "byte 0xe9 in position 1")."""
    data = _padded(bad)
    (work / "block.csv").write_bytes(data)
    src = "<stdin>" if stdin else re.escape(str(work / "block.csv"))
    r = run("solve", "-" if stdin else work / "block.csv", "--config", work / "postcal.yaml",
            "-o", work / "o.csv", input=data if stdin else None)
    refused(r, rf"{src}: line 80: {what}")
    assert not (work / "o.csv").exists()


def test_a_nul_byte_late_in_a_small_csv_is_refused_with_its_line(work):
    """control.csv (THE small-CSV reader) with a NUL byte on line 3,000, past 64 KiB."""
    rows = CONTROL.rstrip(b"\n").split(b"\n")
    extra = [b"Q%05d,1.0,2.0,3.0,0.05,0.05,0.05" % i for i in range(3000)]
    extra[2996] = extra[2996].replace(b"Q", b"Q\x00")
    (work / "control.csv").write_bytes(b"\n".join(rows + extra) + b"\n")
    refused(run("adjust", work / "block.csv", "--config", work / "postcal.yaml", "--control",
                work / "control.csv"), r"control.csv: line 3002: the data hold NUL bytes")


def test_the_byte_scan_counts_lines_across_chunks(tmp_path):
    """A character cut by the end of a chunk is one character; a bad byte in a later chunk is
    named with its line in the file (chunks of 7 bytes)."""
    from postcal.io.inputcheck import bad_byte, file_bad_byte

    text = "ab\nc\u00e9d\n\u20ac\u20ac\u20ac\nxyz\n".encode()
    path = tmp_path / "t.txt"
    path.write_bytes(text)
    for chunk in (1, 2, 3, 7, 1 << 16):
        assert file_bad_byte(path, chunk) is None, chunk
    for pos, byte, kind in ((9, b"\xff", "utf8"), (14, b"\x00", "nul"), (3, b"\xc3", "utf8")):
        broken = text[:pos] + byte + text[pos:]
        path.write_bytes(broken)
        line = broken.count(b"\n", 0, pos) + 1
        for chunk in (1, 2, 5, 7, 1 << 16):
            found = file_bad_byte(path, chunk)
            assert found is not None and (found.kind, found.line) == (kind, line), (pos, chunk, found)
        assert (bad_byte(broken).kind, bad_byte(broken).line) == (kind, line)
    path.write_bytes(text[:-6])  # ends inside the third euro sign
    assert file_bad_byte(path, 4).kind == "utf8" and bad_byte(text[:-6], partial=True) is None


def test_a_file_name_that_is_not_utf8_is_read_and_printed_safely(work):
    """block.csv, control.csv and the outputs named ``bl\\xf6ck...`` (Latin-1 bytes, as an old
    file system gives them): solved (R06: a UnicodeEncodeError traceback through pyarrow), the
    outputs written under those bytes, the name shown as ``bl\\xf6ck.csv`` in the summary, the
    report and the messages."""
    name = os.fsdecode(b"bl\xf6ck")
    (work / f"{name}.csv").write_bytes(BLOCK)
    (work / f"{name}-control.csv").write_bytes(CONTROL)
    args = ("solve", work / f"{name}.csv", "--config", work / "postcal.yaml", "--control",
            work / f"{name}-control.csv", "-o", work / f"{name}-out.csv", "--report",
            work / f"{name}.json")
    r = run(*args)
    assert r.exit_code == 0, r.output
    assert "bl\\xf6ck.csv" in r.output and "\udcf6" not in r.output
    assert os.path.isfile(os.fsencode(work) + b"/bl\xf6ck-out.csv")
    report = json.loads((work / f"{name}.json").read_bytes())  # strict UTF-8 JSON
    assert report["source"].endswith("bl\\xf6ck.csv")
    refused(run(*args), r"bl\\xf6ck-out.csv: exists already")
    refused(_solve(work, work / os.fsdecode(b"n\xf6ne.csv")), r"n\\xf6ne.csv: no such file")


def test_a_text_correction_column_is_an_error_naming_column_and_line(work):
    lines = BLOCK.decode().splitlines()
    rows = [lines[0] + ",dx,dy,dz"] + [line + ",0.001,0,0" for line in lines[1:]]
    rows[6] = rows[6].replace(",0.001,0,0", ",abc,0,0")  # line 7
    (work / "block.csv").write_text("\n".join(rows) + "\n")
    refused(_solve(work, None, "-o", work / "o.csv"), r"line 7: column dx is not a finite number "
            r"\('abc'\)", "earlier run")
    # numbers (and empty cells) accumulate
    rows[6] = rows[6].replace(",abc,0,0", ",,0,0")
    (work / "block.csv").write_text("\n".join(rows) + "\n")
    r = _solve(work, None, "-o", work / "o.csv")
    assert r.exit_code == 0, r.output
    import pandas as pd

    out = pd.read_csv(work / "o.csv")
    pc = out["kind"] == "pc"
    assert np.allclose(out.loc[pc, "dx"].to_numpy()[2:], 0.001)  # pc rows: correction 0
    assert out.loc[5, "dx"] == pytest.approx(out.loc[5, "x"] - float(lines[6].split(",")[4]))


@pytest.mark.parametrize("cell, what", [
    ("abc", r"is not a finite number \('abc'\)"), ("NaN", r"is not a finite number \('NaN'\)"),
    ("inf", r"is not a finite number"), ("-0.003", r"is -0\.003 mm, outside \[1e-06, 1\] mm"),
    ("0", r"is 0 mm, outside"), ("1e9", r"is 1e\+09 mm, outside")])
def test_the_image_sd_column_is_checked(work, cell, what):
    """The documented image_sd column (sd of an image coordinate, mm, written by postcal
    form): a number within the range of a measurement's sd (1e-6 to 1 mm) or empty; anything else exit 2 naming the
    file, the line and the column (R12: abc, -0.003, 1e9, NaN were accepted silently)."""
    lines = BLOCK.decode().splitlines()
    rows = [lines[0] + ",image_sd"] + [line + ",0.004" for line in lines[1:]]
    rows[7] = rows[7][:-len("0.004")] + cell  # line 8
    rows[9] = rows[9][:-len("0.004")]  # line 10: empty, allowed
    (work / "block.csv").write_text("\n".join(rows) + "\n")
    refused(_solve(work, None, "-o", work / "o.csv"),
            rf"{re.escape(str(work / 'block.csv'))}: line 8: column image_sd {what}", "postcal form")
    rows[7] = rows[7][:-len(cell)] + "0.004"
    (work / "block.csv").write_text("\n".join(rows) + "\n")
    r = _solve(work, None, "-o", work / "o.csv")
    assert r.exit_code == 0, r.output


def test_a_fifo_and_a_device_are_named_for_what_they_are(work):
    fifo = work / "pipe.csv"
    os.mkfifo(fifo)
    refused(_solve(work, fifo), "named pipe \\(FIFO\\), not a file")
    refused(_solve(work, "/dev/zero"), "/dev/zero: is a character device")
    refused(_solve(work, work / "none.csv"), "none.csv: no such file")


@pytest.mark.parametrize("src", ["/dev/zero", "endless"])
def test_stdin_is_read_with_a_limit(work, monkeypatch, src):
    class Endless(io.RawIOBase):
        def readable(self) -> bool:
            return True

        def readinto(self, b) -> int:
            row = b"S1,M1,P1,tie,1,2,3\n" * (len(b) // 19)
            b[:len(row)] = row
            return len(row)

    monkeypatch.setattr(postcal.io.inputcheck, "STDIN_LIMIT", 1 << 20)
    stream = open(src, "rb") if src == "/dev/zero" else io.BufferedReader(Endless())
    with stream:
        r = CliRunner().invoke(main, ["solve", "-", "--config", str(work / "postcal.yaml")],
                               input=stream)
    refused(r, "<stdin>: " + ("line 1: the data hold NUL bytes" if src == "/dev/zero" else
                              "more than 1 MiB of data"))


def test_ids_follow_one_rule_in_block_and_control(work):
    """A point id with a trailing space, written identically in both files, is one point."""
    ids = [b"T000_-01", b"T000_+01", b"T009_+00", b"T005_+00"]
    block, control = BLOCK, CONTROL
    for p in ids:
        block = block.replace(b"," + p + b",", b"," + p + b" ,")
        control = control.replace(p + b",", p + b" ,")
    assert block.count(b" ,") > 4
    (work / "block.csv").write_bytes(block)
    (work / "control.csv").write_bytes(control)
    r = run("adjust", work / "block.csv", "--config", work / "postcal.yaml", "--control",
            work / "control.csv", "-o", work / "o.csv")
    assert r.exit_code == 0, r.output
    # and a space in one file only: the same point too
    (work / "control.csv").write_bytes(CONTROL)
    r = run("adjust", work / "block.csv", "--config", work / "postcal.yaml", "--control",
            work / "control.csv", "-o", work / "o.csv", "--force")
    assert r.exit_code == 0, r.output
    b = read_block(work / "block.csv")
    assert "T000_-01" in set(b.point_ids) and "T000_-01 " not in set(b.point_ids)


def test_ids_of_thousands_of_digits_sort_naturally(work):
    long = "9" * 5000
    assert natural_key("S2") < natural_key("S10") < natural_key("S" + long)
    assert natural_key("S" + long + "0") > natural_key("S" + long)
    words = ["S10", "S2", "S02", "A", "S1a", "S1", "7", "007", "10", "x9y10", "x9y9"]
    expect = sorted(words, key=lambda t: ([(0, int(s), "") if s.isdigit() else (1, 0, s)
                                           for s in re.split(r"(\d+)", t) if s], t))
    assert sorted(words, key=lambda t: (natural_key(t), t)) == expect
    text = BLOCK.decode().replace("S1,", f"S{long},")
    (work / "block.csv").write_text(text)
    r = _solve(work)
    assert r.exit_code == 0, r.output


# --- YAML ----------------------------------------------------------------------------------------

def test_yaml_control_characters_are_a_message_with_the_line(work):
    (work / "postcal.yaml").write_bytes(CONFIG.replace(b"# A single", b"# A \x1a single"))
    refused(_solve(work), r"postcal.yaml: line 1, column 5: control character 0x1a")
    with pytest.raises(postcal.errors.InputError, match="line 2, column 1"):
        loads("a: 1\n\x07b: 2\n", "x.yaml")


def test_yaml_integers_are_read_as_yaml_1_2():
    got = loads("a: 010\nb: 0o10\nc: 0x1f\nd: -007\ne: 1_000\nf: 1:30\ng: 1e-8\n", "x")
    assert got == {"a": 10, "b": 8, "c": 31, "d": -7, "e": "1_000", "f": "1:30", "g": 1e-8}


def test_config_from_stdin_is_bytes_and_named_stdin(work):
    r = run("solve", work / "block.csv", "--config", "-", input=b"camera:\n  focal_length: \xff\n")
    refused(r, "<stdin>: not UTF-8 text")
    r = run("solve", work / "block.csv", "--config", "-", input=b"camera:\n  focal_lenght: 152\n")
    out = refused(r, "<stdin>: unknown key camera.focal_lenght")
    assert "stdin.yaml" not in out and "/tmp" not in out
    with open("/dev/zero", "rb") as zero:
        refused(CliRunner().invoke(main, ["solve", str(work / "block.csv"), "--config", "-"],
                                   input=zero), "NUL bytes")


def test_an_image_sd_in_the_wrong_unit_is_refused_by_its_range(work):
    (work / "postcal.yaml").write_bytes(CONFIG.replace(b"camera:\n", b"camera:\n  image_sd: 152\n"))
    refused(_solve(work), r"camera.image_sd must lie between 1e-06 and 0.1 mm")


# --- options -------------------------------------------------------------------------------------

def test_a_huge_thread_count_is_an_option_error(work):
    refused(run("--threads", "99999999999999999999", "solve", work / "block.csv"),
            "between 0 .* and 4096")


@pytest.mark.parametrize("option, value", [("--height", "1e-300"), ("--height", "1e9"),
                                           ("--sd", "1e200"), ("--sd", "1e-300")])
def test_predict_resection_ranges(option, value):
    args = {"--height": "1520", "--sd": "0.005", option: value}
    r = run("predict", "resection", "--image-points", SAMPLES / "photo" / "image_points.csv",
            "--focal-length", "152", *[x for kv in args.items() for x in kv])
    refused(r, f"{option}.*not in the range")


def test_simulate_refuses_a_block_it_cannot_make(tmp_path):
    sim = tmp_path / "sim.yaml"
    for text in ("flight: {strips: 100, photos: 500}\n",
                 "flight: {strips: 100, photos: 500}\npoints: {pass_points: 1000}\n",
                 "flight: {strips: 20, photos: 100}\npoints: {pass_points: 300}\n"):
        sim.write_text(text)
        refused(run("simulate", "--config", sim, "--out", tmp_path / "out"),
                "models .* rows; postcal simulate makes at most 20,000 models and 500,000 rows")
        assert not (tmp_path / "out").exists()


# --- COLMAP --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def colmap(tmp_path_factory):
    from ..formation.test_form import _colmap, _simulated, _spec

    tmp = tmp_path_factory.mktemp("colmap")
    spec = _spec(0.0, False)
    sim, lay, meas, _ = _simulated(spec)
    _colmap(tmp / "model", spec, lay, meas, 0.0, (1.0, np.eye(3), np.zeros(3)))
    (tmp / "camera.yaml").write_text("pixel_size: 0.01\nsd: 0.003\n")
    return tmp, lay


def _copy(colmap, tmp_path: Path) -> Path:
    import shutil

    shutil.copytree(colmap[0] / "model", tmp_path / "model")
    return tmp_path / "model"


def _form(folder: Path, camera: Path, out: Path, *extra):
    return run("form", folder, "--camera", camera, "-o", out, "--placement", "chain", "--models",
               out.with_suffix(".models.csv"), *extra)


@pytest.mark.parametrize("text", ["- 1\n- 2\n", "0.01\n", "true\n"])
def test_a_colmap_camera_file_that_is_not_a_mapping(colmap, tmp_path, text):
    cam = tmp_path / "camera.yaml"
    cam.write_text(text)
    refused(_form(colmap[0] / "model", cam, tmp_path / "b.csv"),
            rf"{cam}: the camera file must be a mapping")


def test_colmap_files_byte_order_mark_duplicates_and_a_huge_quaternion(colmap, tmp_path):
    folder = _copy(colmap, tmp_path)
    cam = colmap[0] / "camera.yaml"
    ok = _form(folder, cam, tmp_path / "ref.csv")
    assert ok.exit_code == 0, ok.output
    cams = folder / "cameras.txt"
    cams.write_bytes(b"\xef\xbb\xbf" + cams.read_bytes())  # a byte-order mark
    images = folder / "images.txt"
    text = images.read_text()
    lines = text.splitlines()
    f = lines[1].split()
    q = np.array([float(v) for v in f[1:5]])
    lines[1] = " ".join([f[0], *(repr(float(v)) for v in q * 1e160), *f[5:]])  # same rotation
    images.write_text("\n".join(lines) + "\n")
    r = _form(folder, cam, tmp_path / "b.csv")
    assert r.exit_code == 0, r.output
    assert "Warning" not in r.output
    assert (tmp_path / "b.csv").read_bytes() == (tmp_path / "ref.csv").read_bytes()
    dup = lines[:3] + [lines[3].replace(lines[3].split()[0], f[0], 1)] + lines[4:]
    images.write_text("\n".join(dup) + "\n")
    refused(_form(folder, cam, tmp_path / "c.csv"), r"images.txt: line 4: IMAGE_ID 1 is also on "
            r"line 2")
    images.write_text(text)
    pts = folder / "points3D.txt"
    plines = pts.read_text().splitlines()
    pts.write_text("\n".join(plines + [plines[3]]) + "\n")
    refused(_form(folder, cam, tmp_path / "c.csv"), rf"points3D.txt: line {len(plines) + 1}: "
            r"POINT3D_ID \d+ is also on line 4")


def test_colmap_with_strips_does_not_need_exposure_order(colmap, tmp_path):
    folder = _copy(colmap, tmp_path)
    lay = colmap[1]
    cam = colmap[0] / "camera.yaml"
    # image names not in exposure order: the strips cannot be found from the positions
    rename = {p: f"IMG_{(7 * i) % len(lay.photo_ids):03d}" for i, p in enumerate(lay.photo_ids)}
    images = folder / "images.txt"
    text = images.read_text()
    for old, new in rename.items():
        text = text.replace(f" {old}.tif", f" {new}.tif")
    images.write_text(text)
    r = _form(folder, cam, tmp_path / "a.csv")
    assert r.exit_code == 2 and "--strips" in r.output, r.output
    strips = tmp_path / "strips.csv"
    rows = ["strip,photo"] + [f"{p[:2]},{rename[p]}" for p in lay.photo_ids]
    strips.write_text("\n".join(rows) + "\n")
    r = _form(folder, cam, tmp_path / "b.csv", "--strips", strips)
    assert r.exit_code == 0, r.output


def test_a_photo_id_of_thousands_of_digits(colmap, tmp_path):
    folder = _copy(colmap, tmp_path)
    images = folder / "images.txt"
    photo = colmap[1].photo_ids[0]
    images.write_text(images.read_text().replace(f" {photo}.tif", f" {'7' * 5000}.tif"))
    r = _form(folder, colmap[0] / "camera.yaml", tmp_path / "b.csv")
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert r.exit_code in (0, 2) and "Traceback" not in r.output, r.output


# --- report.json ---------------------------------------------------------------------------------

def strip_report(folder: Path) -> dict:
    """The report.json of samples/strip, solved into ``folder``."""
    r = run("-q", "solve", STRIP / "block.csv", "--config", STRIP / "postcal.yaml", "--report",
            folder / "r.json")
    assert r.exit_code == 0, r.output
    return json.loads((folder / "r.json").read_text())


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    return strip_report(tmp_path_factory.mktemp("report"))


def _set(doc, path, value):
    node = doc
    for k in path[:-1]:
        node = node[k]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value


@pytest.mark.parametrize("path, value, where", [
    (("block", "sigma0"), "abc", r"\$\.block\.sigma0: must be a number or null, not text 'abc'"),
    (("strips",), [1, 2], r"\$\.strips: must be a mapping, not a list"),
    (("figures", "geometry", "base"), KeyError, r"\$\.figures\.geometry: lacks the field 'base'"),
    (("figures", "pairs", "x"), [1.0], r"\$\.figures\.pairs\.y: has \d+ elements, "
                                       r"\$\.figures\.pairs\.x has 1"),
    (("figures", "pairs", "before", 0), [1.0, [2.0]], r"\$\.figures\.pairs\.before\[0\]"),
    (("block", "parameters", "phi1"), {"sigma": 1}, r"\$\.block\.parameters\.phi1"),
    (("counts",), {"rows": True}, r"\$\.counts"),
    (("config",), [[[]]] * 2, r"\$\.config: must be a mapping"),
])
def test_a_malformed_report_names_the_json_path(report, tmp_path, path, value, where):
    doc = copy.deepcopy(report)
    _set(doc, path, value)
    f = tmp_path / "r.json"
    f.write_text(json.dumps(doc))
    with pytest.raises(postcal.errors.InputError, match=rf"{f}: {where}"):
        load_report(str(f))


@pytest.mark.parametrize("field, value, what", [
    ("y_nodes", [], r"y_nodes: must have at least 3 elements, not 0"),
    ("y_nodes", [0.0, 0.0, 0.0], r"y_nodes: are all 0"),
    ("y_nodes", [90.0, 0.0, -90.0, 45.0, -45.0], r"y_nodes: has 5 elements, \$\.config\.p_field\.rows is 3"),
    ("focal_length", 0, r"focal_length: must be at least 1\.0, not 0"),
    ("base", 0, r"base: must be more than 0, not 0"),
    ("base", -900.0, r"base: must be more than 0"),
    ("height", 0.0, r"height: is 0 m against a base of"),
    ("x_node", 0, r"x_node: must be at least 0\.01, not 0"),
    ("y_nodes", [1e-300, 0.0, -1e-300], r"y_nodes: must be the rows' image y from \+y_n to -y_n"),
    ("y_nodes", [90.0, 10.0, -90.0], r"y_nodes: must be the rows' image y .*90, 0, -90"),
    ("x_node", 1e60, r"x_node: must be at most"),
])
def test_report_geometry_that_cannot_be_drawn_is_refused(report, tmp_path, field, value, what):
    """An edited figures.geometry (R09: y_nodes [] gave a ValueError traceback from the figure
    worker; R10: focal_length 0 or base 0 gave exit 1 "failed numerically
    (ZeroDivisionError)"): exit 2 naming the file and the field, nothing drawn."""
    doc = copy.deepcopy(report)
    doc["figures"]["geometry"][field] = value
    f = tmp_path / "r.json"
    f.write_text(json.dumps(doc))
    refused(run("report", f, "--out", tmp_path / "fig"),
            rf"{re.escape(str(f))}: \$\.figures\.geometry\.{what}")
    assert not (tmp_path / "fig").exists()


def test_a_deeply_nested_report_is_refused(tmp_path, report):
    f = tmp_path / "r.json"
    for text in ("[" * 100_000 + "]" * 100_000, json.dumps({**report, "notes": [[[[[[]]]]]] * 0
                                                           + [eval("[" * 70 + "]" * 70)]})):
        f.write_text(text)
        with pytest.raises(postcal.errors.InputError, match="nested more than 64 levels"):
            load_report(str(f))
    f.write_text('{"postcal_report": NaN}')
    with pytest.raises(postcal.errors.InputError, match="NaN is not JSON"):
        load_report(str(f))


def test_report_cli_refuses_a_malformed_report_and_stdin_zeros(report, tmp_path):
    pytest.importorskip("matplotlib")
    doc = copy.deepcopy(report)
    doc["figures"]["pairs"]["y"] = doc["figures"]["pairs"]["y"][:-1]
    (tmp_path / "r.json").write_text(json.dumps(doc))
    refused(run("report", tmp_path / "r.json", "--out", tmp_path / "fig"), r"\$\.figures\.pairs")
    assert not (tmp_path / "fig").exists()
    with open("/dev/zero", "rb") as zero:
        refused(CliRunner().invoke(main, ["report", "-", "--out", str(tmp_path / "fig")],
                                   input=zero), "<stdin>: line 1: the data hold NUL bytes")
    refused(run("report", "/dev/zero", "--out", tmp_path / "fig"), "character device")


