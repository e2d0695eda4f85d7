"""Round trips of the four reconstruction formats: a block simulated from photos written by
the format's own conventions (tests/io/sfm_writers.py), read and formed; the image
coordinates after each camera's reduction are the error-free ones to 1e-9 mm and the formed
block is the one of the measurement-CSV route, with one and with several cameras, with
decentering and affinity."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from click.testing import CliRunner

from postcal.actions.form import read_reconstruction
from postcal.cli import main
from postcal.io.sfm import find_format, to_inputs

from . import sfm_writers as W

FORMATS = ["colmap-bin", "colmap-text", "opensfm", "bundler", "openmvg"]
K = (-0.02, 0.003, 0.0)  # OpenCV's radial coefficients (normalised radius): 0.4 mm at 100 mm


def _cameras(fmt: str, case: str) -> tuple[list[W.SimCamera], list[int]]:
    """The cameras of a case, each format's terms in the file and the others in camera.yaml;
    the camera of each of the 10 photos (the first has most: it is the reference, f = 152)."""
    if case == "one":
        return [W.SimCamera("1", k=K, pp=(12.5, -7.25))], [0] * 10
    native_p = fmt != "bundler"
    native_b = fmt in ("colmap-bin", "colmap-text", "opensfm")
    k3 = 0.0005 if fmt != "bundler" else 0.0

    def camera(cid: str, f: float, pixel: float, k: tuple[float, float, float],
               p: tuple[float, float], b1: float, size: int) -> W.SimCamera:
        return W.SimCamera(cid, f=f, pixel=pixel, k=k, pp=(12.5, -7.25) if fmt != "bundler" else (0.0, 0.0),
                           p=p if native_p else (0.0, 0.0),
                           yaml_p=(0.0, 0.0) if native_p else (p[1] / f, -p[0] / f),
                           aspect=1 + b1 if native_b else 1.0,
                           yaml_b=(0.0, 0.0) if native_b else (b1, 0.0), size=(size, size))

    cams = [camera("1", 152.0, 0.01, (K[0], K[1], k3), (3e-4, -2e-4), 3e-4, 23000),
            camera("2", 120.0, 0.008, (0.01, 0.0, 0.0), (-1e-4, 2e-4), -2e-4, 28000),
            camera("3", 153.3, 0.012, (-0.005, 0.001, 0.0), (0.0, 1e-4), 0.0, 19000)]
    return cams, [[0, 0, 1, 0, 2][i % 5] for i in range(10)]


def _write(fmt: str, b: W.SimBlock, folder: Path) -> tuple[Path, dict[str, str]]:
    """The reconstruction in ``folder`` and camera.yaml; returns MEASUREMENTS and point id -> the
    format's point id."""
    ids = {b.lay.point_ids[j]: b.lay.point_ids[j] for j in b.points}
    camera_ids = [c.id for c in b.cameras]
    if fmt in ("colmap-bin", "colmap-text"):
        (W.write_colmap_binary if fmt == "colmap-bin" else W.write_colmap_text)(b, folder)
        ids = W.colmap_ids(b)
    elif fmt == "opensfm":
        W.write_opensfm(b, folder, W.flight_times(b))
    elif fmt == "bundler":
        ids = W.write_bundler(b, folder)
        camera_ids = W.bundler_camera_ids(b)
    else:
        ids = W.write_openmvg(b, folder)
        camera_ids = [str(j) for j in range(len(b.cameras))]
    b.camera_yaml(folder.parent / f"camera_{fmt}.yaml", camera_ids)
    return folder, ids


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _keyed(path: Path, ids: dict[str, str] | None = None) -> pd.DataFrame:
    """x, y, z of block.csv by (the model's two photos, point): independent of the model ids."""
    back = {v: k for k, v in (ids or {}).items()}
    t = pd.read_csv(path, dtype={"point": str})
    t["point"] = t["point"].map(lambda p: back.get(p, p))
    pcs = t[t["kind"] == "pc"].groupby("model")["point"].agg(lambda s: "|".join(sorted(s)))
    return t.assign(key=t["model"].map(pcs) + "/" + t["point"]).set_index("key")[["x", "y", "z"]]


@functools.cache
def _block(case: str, fmt: str) -> W.SimBlock:
    cams, of = _cameras(fmt, case)
    return W.sim_block(cams, lambda i: of[i])


@pytest.fixture(scope="module")
def csv_route(tmp_path_factory) -> Path:
    """The measurement-CSV route of the error-free photos (the same for every case: the same
    photos and rays, f = 152 mm): the block formed from measurements.csv and centres.csv."""
    tmp = tmp_path_factory.mktemp("csv")
    b = _block("one", "colmap-bin")
    b.csv_route(tmp)
    r = run("form", tmp / "measurements.csv", "--camera", tmp / "camera_csv.yaml", "--centres",
            tmp / "centres.csv", "-o", tmp / "block.csv")
    assert r.exit_code == 0, r.output
    return tmp


@pytest.mark.parametrize("case", ["one", "several"])
@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip(fmt, case, tmp_path, csv_route):
    """Each camera's reduction gives the error-free image coordinates (1e-9 mm) and form gives
    the block of the CSV route; several cameras: decentering and affinity (in the file where the
    format has them, else in camera.yaml), cameras of 120 and 153.3 mm with pixels of 8 and
    12 um reduced to the reference camera's 152 mm."""
    b = _block(case, fmt)
    source, ids = _write(fmt, b, tmp_path / "rec")
    camera = tmp_path / f"camera_{fmt}.yaml"
    kind, files = find_format(source)
    assert kind == fmt
    meas, cam, flight = to_inputs(read_reconstruction(kind, files),
                                  yaml.safe_load(camera.read_text()), str(camera))
    assert cam.focal_length == pytest.approx(152.0, abs=1e-12)
    xy, _ = cam.reduce(meas.photo, meas.xy)
    back = {v: k for k, v in ids.items()}
    got = pd.DataFrame({"photo": meas.photo, "point": [back[p] for p in meas.point],
                        "x": xy[:, 0], "y": xy[:, 1]}).set_index(["photo", "point"])
    truth = pd.DataFrame({"photo": np.array(b.lay.photo_ids)[b.photo],
                          "point": np.array(b.lay.point_ids)[b.point], "x": b.xy[:, 0],
                          "y": b.xy[:, 1]}).set_index(["photo", "point"])
    assert got.index.sort_values().equals(truth.index.sort_values())  # every observation, once
    assert np.abs(got.loc[truth.index].to_numpy() - truth.to_numpy()).max() < 1e-9
    assert [len(p) for _, p in flight.strips] == [5, 5]
    if fmt == "opensfm":
        assert flight.source.startswith("capture times and GNSS positions") and not flight.inferred
    r = run("form", source, "--camera", camera, "--centres", csv_route / "centres.csv", "-o",
            tmp_path / "block.csv")
    assert r.exit_code == 0, r.output
    assert "formed 8 of 8 models in 2 strips (centres)" in r.output
    if case == "several":
        assert "3 cameras; image coordinates reduced to the camera constant 152.000 mm" in r.output
    a, e = _keyed(tmp_path / "block.csv", ids), _keyed(csv_route / "block.csv")
    assert a.index.sort_values().equals(e.index.sort_values())
    assert np.abs(a.loc[e.index].to_numpy() - e.to_numpy()).max() < 1e-7  # m


def test_colmap_binary_and_text_give_the_same_block(tmp_path):
    """The binary model and its text export (COLMAP writes the text with 17 digits) give the
    same block; a text of 12 digits differs by its rounding only (the centres, 5.2e6 m, to
    5e-6 m; the pixels to 1e-8)."""
    b = _block("several", "colmap-bin")
    blocks = {}
    for name, write in (("bin", W.write_colmap_binary), ("txt", W.write_colmap_text),
                        ("txt12", lambda blk, f: W.write_colmap_text(blk, f, digits=12))):
        write(b, tmp_path / name)
        b.camera_yaml(tmp_path / "camera.yaml", ["1", "2", "3"])
        r = run("form", tmp_path / name, "--camera", tmp_path / "camera.yaml", "-o",
                tmp_path / f"{name}.csv", "--models", tmp_path / f"{name}_models.csv")
        assert r.exit_code == 0, r.output
        blocks[name] = _keyed(tmp_path / f"{name}.csv")
    assert blocks["bin"].index.equals(blocks["txt"].index)
    assert np.abs(blocks["bin"].to_numpy() - blocks["txt"].to_numpy()).max() < 1e-9
    d12 = np.abs(blocks["bin"].to_numpy() - blocks["txt12"].loc[blocks["bin"].index].to_numpy())
    assert 1e-9 < d12.max() < 1e-4, d12.max()


def test_a_strip_file_replaces_the_flight_of_a_reconstruction(tmp_path):
    """--strips over OpenSfM's capture times: the strips and their order of the file."""
    b = _block("one", "opensfm")
    source, _ = _write("opensfm", b, tmp_path / "rec")
    photos = list(reversed(b.lay.photo_ids[:5]))  # strip 1 against its times
    pd.DataFrame({"strip": "A", "photo": photos}).to_csv(tmp_path / "strips.csv", index=False)
    r = run("form", source, "--camera", tmp_path / "camera_opensfm.yaml", "--strips",
            tmp_path / "strips.csv", "-o", tmp_path / "block.csv")
    assert r.exit_code == 0, r.output
    models = pd.read_csv(tmp_path / "models.csv")
    assert list(models["left"]) == photos[:-1] and list(models["right"]) == photos[1:]
    assert set(models["strip"]) == {"A"}
