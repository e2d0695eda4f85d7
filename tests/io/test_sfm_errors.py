"""Malformed reconstructions: every reader's bad input (cut short, a wrong magic or version, ids
that do not resolve, NaN, huge counts) is exit 2 naming the file and the line or record; no
count makes a reader allocate more than its file holds.  And which format a path holds."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import pytest
from click.testing import CliRunner

from postcal.cli import main

from . import sfm_writers as W


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> Path:
    """One strip of 3 photos in every format, camera.yaml beside them."""
    tmp = tmp_path_factory.mktemp("sfm")
    b = W.sim_block([W.SimCamera("1", k=(-0.02, 0.003, 0.0), p=(1e-4, 0.0))], strips=1, photos=3)
    W.write_colmap_binary(b, tmp / "colmap-bin")
    W.write_colmap_text(b, tmp / "colmap-text")
    W.write_opensfm(b, tmp / "opensfm", W.flight_times(b))
    W.write_bundler(b, tmp / "bundler")
    W.write_openmvg(b, tmp / "openmvg")
    (tmp / "camera.yaml").write_text("pixel_size: 0.01\nsd: 0.003\n")
    return tmp


def _form(written: Path, tmp: Path, name: str, *extra: str):
    folder = tmp / name
    if not folder.exists():
        shutil.copytree(written / name, folder)
    return run("form", folder, "--camera", written / "camera.yaml", "-o", tmp / "b.csv",
               "--placement", "chain", "--force", *extra)


def _fails(r, *words: str) -> str:
    assert r.exit_code == 2, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert r.output.startswith("postcal: error: "), r.output
    for w in words:
        assert w in r.output, (w, r.output)
    assert "Traceback" not in r.output
    return r.output


def test_every_format_forms(written, tmp_path):
    for name in ("colmap-bin", "colmap-text", "opensfm", "bundler", "openmvg"):
        r = _form(written, tmp_path, name)
        assert r.exit_code == 0, (name, r.output)
        assert "formed 2 of 2 models in 1 strips (chain)" in r.output


# --- COLMAP binary -------------------------------------------------------------------------


def _edit(path: Path, at: int, new: bytes, cut: bool = False) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:at] if cut else data[:at] + new + data[at + len(new):])


@pytest.mark.parametrize("file, at, new, words", [
    ("cameras.bin", 0, struct.pack("<Q", 2 ** 62), ["cameras.bin: the number of cameras is "
                                                    "4611686018427387904, but"]),
    ("cameras.bin", 12, struct.pack("<i", 99), ["cameras.bin: record 1: camera model id 99"]),
    ("cameras.bin", 32, struct.pack("<d", float("nan")), ["cameras.bin: record 1 (camera 1)",
                                                          "finite"]),
    ("images.bin", 0, struct.pack("<Q", 2 ** 40), ["images.bin: the number of images"]),
    ("images.bin", 8 + 4, struct.pack("<d", float("inf")), ["images.bin: record 1 (image "
                                                            "S1F001.tif)", "finite"]),
    ("images.bin", 8 + 60, struct.pack("<I", 7), ["images.bin: record 1 (image S1F001.tif): "
                                                  "camera 7 is not in cameras.bin"]),
    ("images.bin", 8 + 64 + 11, struct.pack("<Q", 2 ** 50), ["the number of 2-D points of "
                                                             "record 1 (image S1F001.tif) is"]),
    ("images.bin", 8 + 64 + 11 + 8 + 16, struct.pack("<Q", 9999), ["images.bin: record 1 (image "
                                                                  "S1F001.tif): point 9999 is "
                                                                  "not in points3D.bin"]),
    ("points3D.bin", 8 + 51 - 8, struct.pack("<Q", 2 ** 61), ["points3D.bin: record 1: a track "
                                                              "of 2305843009213693952"]),
    ("points3D.bin", 0, struct.pack("<Q", 10 ** 6), ["points3D.bin: the number of points is "
                                                     "1000000, but"]),
])
def test_bad_colmap_binary(written, tmp_path, file, at, new, words):
    shutil.copytree(written / "colmap-bin", tmp_path / "m")
    _edit(tmp_path / "m" / file, at, new)
    _fails(_form(written, tmp_path, "m"), *words)


@pytest.mark.parametrize("file", ["cameras.bin", "images.bin", "points3D.bin"])
def test_colmap_binary_cut_short_or_with_bytes_after(written, tmp_path, file):
    size = (written / "colmap-bin" / file).stat().st_size
    for k, cut in enumerate((size - 3, size // 2, 5)):
        shutil.copytree(written / "colmap-bin", tmp_path / f"m{k}")
        _edit(tmp_path / f"m{k}" / file, cut, b"", cut=True)
        out = _fails(_form(written, tmp_path, f"m{k}"), file)
        assert "cut short" in out or "the number of" in out or "no terminating NUL" in out, out
    shutil.copytree(written / "colmap-bin", tmp_path / "extra")
    with open(tmp_path / "extra" / file, "ab") as f:
        f.write(b"\0\0\0")
    _fails(_form(written, tmp_path, "extra"), file, "3 bytes after the last record")


def test_colmap_fisheye_and_rational_models_are_refused_by_name(written, tmp_path):
    for model, params, reason in ((5, 8, "a fisheye model"), (6, 12, "rational radial")):
        folder = tmp_path / f"m{model}"
        shutil.copytree(written / "colmap-bin", folder)
        values = [15200.0, 15200.0, 11500.0, 11500.0] + [0.01] * (params - 4)
        (folder / "cameras.bin").write_bytes(struct.pack("<QIiQQ", 1, 1, model, 23000, 23000)
                                             + struct.pack(f"<{params}d", *values))
        _fails(_form(written, tmp_path, folder.name), "cameras.bin: record 1 (camera 1): camera "
               "model", "is not supported", reason)


# --- OpenSfM -------------------------------------------------------------------------------


def _json_edit(path: Path, edit) -> None:
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


def _first_shot(doc):
    return next(iter(doc[0]["shots"].values()))


@pytest.mark.parametrize("edit, words", [
    (lambda d: _first_shot(d).update(camera="nope"), ["reconstruction.json: shot S1F001.JPG: "
                                                      "camera nope is not"]),
    (lambda d: _first_shot(d).update(rotation=[1.0, "x", 0.0]), ["shot S1F001.JPG: rotation"]),
    (lambda d: d[0]["cameras"]["1"].update(projection_type="fisheye_opencv"),
     ["camera model fisheye_opencv of camera 1", "not supported: a fisheye model"]),
    (lambda d: d[0]["cameras"]["1"].update(width=0), ["camera 1: width and height"]),
    (lambda d: d[0].update(points={}), ["tracks.csv: no observation of a shot and a point"]),
    (lambda d: d.clear(), ["a list of reconstructions"]),
])
def test_bad_opensfm_reconstruction(written, tmp_path, edit, words):
    shutil.copytree(written / "opensfm", tmp_path / "m")
    _json_edit(tmp_path / "m" / "reconstruction.json", edit)
    _fails(_form(written, tmp_path, "m"), *words)


def test_opensfm_nan_and_cut_json(written, tmp_path):
    shutil.copytree(written / "opensfm", tmp_path / "m")
    path = tmp_path / "m" / "reconstruction.json"
    text = path.read_text()
    path.write_text(text.replace('"k1": -0.02', '"k1": NaN', 1))
    _fails(_form(written, tmp_path, "m"), "reconstruction.json: NaN is not a number")
    path.write_text(text[: len(text) // 2])
    _fails(_form(written, tmp_path, "m"), "reconstruction.json: line", "not JSON")


@pytest.mark.parametrize("edit, words", [
    (lambda t: t.replace("OPENSFM_TRACKS_VERSION_v2", "OPENSFM_TRACKS_VERSION_v9"),
     ["tracks.csv: line 1", "unknown version"]),
    (lambda t: t.replace("\t-1\t-1\n", "\t-1\n", 1), ["tracks.csv: line 2: 10 tab-separated fields"]),
    (lambda t: "\n".join(line if i != 3 else "\t".join(line.split("\t")[:3] + ["nan"]
                                                       + line.split("\t")[4:])
                         for i, line in enumerate(t.split("\n"))), ["tracks.csv: line 4: x, y"]),
    (lambda t: t.replace("S1F00", "X1F00"), ["no observation of a shot"]),
])
def test_bad_opensfm_tracks(written, tmp_path, edit, words):
    shutil.copytree(written / "opensfm", tmp_path / "m")
    path = tmp_path / "m" / "tracks.csv"
    path.write_text(edit(path.read_text()))
    _fails(_form(written, tmp_path, "m"), *words)


# --- Bundler -------------------------------------------------------------------------------


@pytest.mark.parametrize("edit, words", [
    (lambda ls: ls.__setitem__(0, "# Bundle file v0.4"), ["bundle.out: line 1", "v0.3"]),
    (lambda ls: ls.__setitem__(1, "3 99999999999"), ["bundle.out: line 2: 3 cameras and "
                                                     "99999999999 points need"]),
    (lambda ls: ls.__setitem__(2, "15200 abc 0"), ["bundle.out: line 3: f k1 k2 of camera 0 must "
                                                   "be numbers"]),
    (lambda ls: ls.__setitem__(3, "1 0 nan"), ["bundle.out: line 4: row 1 of R of camera 0 must "
                                               "be finite"]),
    (lambda ls: ls.__setitem__(3, "2 0 0"), ["bundle.out: line 4: R of camera 0 is not a rotation"]),
    (lambda ls: ls.__setitem__(19, "1 7 0 1.0 2.0"), ["bundle.out: line 20: point 0 is seen in "
                                                      "camera 7"]),
    (lambda ls: ls.__setitem__(19, "2 0 0 1.0"), ["bundle.out: line 20: the view list of point 0"]),
])
def test_bad_bundler(written, tmp_path, edit, words):
    shutil.copytree(written / "bundler", tmp_path / "m")
    path = tmp_path / "m" / "bundle.out"
    lines = path.read_text().split("\n")
    edit(lines)
    path.write_text("\n".join(lines))
    _fails(_form(written, tmp_path, "m"), *words)


def test_bundler_list_must_match(written, tmp_path):
    shutil.copytree(written / "bundler", tmp_path / "m")
    lst = tmp_path / "m" / "list.txt"
    lst.write_text("\n".join(lst.read_text().split("\n")[:2]))
    _fails(_form(written, tmp_path, "m"), "list.txt: 2 images, but the bundle file has 3 cameras")


# --- OpenMVG -------------------------------------------------------------------------------


@pytest.mark.parametrize("edit, words", [
    (lambda d: d.update(sfm_data_version="0.2"), ["sfm_data_version 0.2"]),
    (lambda d: d["structure"][0]["value"]["observations"][0].update(key=77),
     ["sfm_data.json: structure[0] (landmark 1000): observed in view 77, which is not in views"]),
    (lambda d: d["extrinsics"].pop(0), ["observed in view 10, which has no pose"]),
    (lambda d: d["views"][1]["value"].update(polymorphic_id=5), ["views[1] (view 11): "
                                                                 "polymorphic_id 5 names no type"]),
    (lambda d: d["views"][0]["value"]["ptr_wrapper"]["data"].update(id_intrinsic=4),
     ["views[0] (view 10): id_intrinsic 4 is not in intrinsics"]),
    (lambda d: d["intrinsics"][0]["value"].update(polymorphic_name="fisheye"),
     ["camera model fisheye of camera 0", "not supported: a fisheye model"]),
    (lambda d: d["intrinsics"][0]["value"]["ptr_wrapper"]["data"].update(disto_t2=[0.1]),
     ["intrinsics[0] (intrinsic 0): disto_t2 must be 5 numbers"]),
    (lambda d: d["extrinsics"][0]["value"].update(rotation=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]),
     ["extrinsics[0] (pose 100): rotation must be a rotation matrix"]),
    (lambda d: d.update(structure=[{"key": 1, "value": "x"}]), ["structure[0] (landmark 1): "
                                                                "observations"]),
])
def test_bad_openmvg(written, tmp_path, edit, words):
    shutil.copytree(written / "openmvg", tmp_path / "m")
    _json_edit(tmp_path / "m" / "sfm_data.json", edit)
    _fails(_form(written, tmp_path, "m"), *words)


def test_openmvg_infinity_is_refused(written, tmp_path):
    shutil.copytree(written / "openmvg", tmp_path / "m")
    _json_edit(tmp_path / "m" / "sfm_data.json",  # json writes inf as Infinity
               lambda d: d["intrinsics"][0]["value"]["ptr_wrapper"]["data"].update(
                   focal_length=float("inf")))
    _fails(_form(written, tmp_path, "m"), "sfm_data.json: Infinity is not a number")


# --- which format ----------------------------------------------------------------------------


@pytest.mark.parametrize("name, drop, missing", [
    ("colmap-bin", "points3D.bin", "a COLMAP binary model needs cameras.bin, images.bin, "
                                   "points3D.bin; missing: points3D.bin"),
    ("colmap-text", "images.txt", "missing: images.txt"),
    ("opensfm", "tracks.csv", "an OpenSfM reconstruction needs reconstruction.json, tracks.csv; "
                              "missing: tracks.csv"),
    ("bundler", "list.txt", "missing: list.txt"),
])
def test_a_half_present_folder_names_what_is_missing(written, tmp_path, name, drop, missing):
    shutil.copytree(written / name, tmp_path / "m")
    (tmp_path / "m" / drop).unlink()
    _fails(_form(written, tmp_path, "m"), missing)


def test_which_format(written, tmp_path):
    (tmp_path / "empty").mkdir()
    _fails(_form(written, tmp_path, "empty"), "no reconstruction in the folder", "sfm_data.json")
    (tmp_path / "empty" / "sfm_data.bin").write_bytes(b"\0")
    _fails(_form(written, tmp_path, "empty"), "sfm_data.bin is not read: convert it")
    # both COLMAP models: the binary one (COLMAP's own preference)
    both = tmp_path / "both"
    shutil.copytree(written / "colmap-bin", both)
    for f in (written / "colmap-text").iterdir():
        shutil.copy(f, both)
    (both / "cameras.txt").write_text("garbage\n")
    r = _form(written, tmp_path, "both")
    assert r.exit_code == 0, r.output
    r = _form(written, tmp_path, "both", "--format", "colmap-text")
    _fails(r, "cameras.txt: line 1")
    # two formats in one folder: say which
    two = tmp_path / "two"
    shutil.copytree(written / "opensfm", two)
    shutil.copy(written / "openmvg" / "sfm_data.json", two)
    _fails(_form(written, tmp_path, "two"), "an OpenSfM reconstruction and an OpenMVG scene",
           "--format opensfm or openmvg")
    assert _form(written, tmp_path, "two", "--format", "openmvg").exit_code == 0
    # an OpenDroneMap project: its opensfm folder; the files as arguments
    shutil.copytree(written / "opensfm", tmp_path / "odm" / "opensfm")
    for source in (tmp_path / "odm", written / "openmvg" / "sfm_data.json",
                   written / "opensfm" / "reconstruction.json", written / "bundler" / "bundle.out"):
        r = run("form", source, "--camera", written / "camera.yaml", "-o", tmp_path / "o.csv",
                "--placement", "chain", "--force")
        assert r.exit_code == 0, (source, r.output)
    odm = tmp_path / "odm2"
    odm.mkdir()
    shutil.copy(written / "bundler" / "bundle.out", odm / "bundle_r000.out")
    shutil.copy(written / "bundler" / "list.txt", odm / "list_r000.txt")
    r = run("form", odm / "bundle_r000.out", "--camera", written / "camera.yaml", "-o",
            tmp_path / "o.csv", "--placement", "chain", "--force")
    assert r.exit_code == 0, r.output
    (odm / "list_r000.txt").unlink()
    _fails(run("form", odm / "bundle_r000.out", "--camera", written / "camera.yaml", "-o",
               tmp_path / "o.csv", "--force"), "bundle_r000.out", "missing", "list_r000.txt")


def test_the_pixel_size_and_the_cameras_of_camera_yaml(written, tmp_path):
    cam = tmp_path / "c.yaml"
    cam.write_text("sd: 0.003\n")
    _fails(run("form", written / "colmap-bin", "--camera", cam, "-o", tmp_path / "o.csv"),
           "cameras.bin: record 1 (camera 1): a reconstruction is in pixels: give the pixel size")
    cam.write_text("cameras: {9: {pixel_size: 0.01}}\n")
    _fails(run("form", written / "colmap-bin", "--camera", cam, "-o", tmp_path / "o.csv"),
           "c.yaml: cameras.9 is not a camera of the reconstruction; its cameras are 1")
    cam.write_text("cameras: {1: {pixel_size: 0.01, focal: 3}}\n")
    _fails(run("form", written / "colmap-bin", "--camera", cam, "-o", tmp_path / "o.csv"),
           "c.yaml: cameras.1: unknown key focal")
    cam.write_text("cameras: {1: {pixel_size: 0.01}}\n")
    r = run("form", written / "colmap-bin", "--camera", cam, "-o", tmp_path / "o.csv",
            "--placement", "chain")
    assert r.exit_code == 0, r.output
    cam.write_text("focal_length: 152\ncameras: {1: {}}\n")  # a CSV has one camera
    (tmp_path / "m.csv").write_text("photo,point,x,y\n")
    _fails(run("form", tmp_path / "m.csv", "--camera", cam, "-o", tmp_path / "o2.csv",
               "--strips", tmp_path / "m.csv", "--force"), "the key cameras")
