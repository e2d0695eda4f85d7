"""Writers of the four reconstruction formats for the round trips of ``postcal form``: a block
simulated from photos (:mod:`postcal.simulation`) written as COLMAP (binary and text), OpenSfM,
Bundler v0.3 and OpenMVG files, each from the format's own documentation (the references of
the readers' docstrings), not from postcal's readers or its camera model.

Each photo's camera projects the photo's exact rays: normalised coordinates u = X/Z, v = Y/Z
of the camera frame (x right, y down, z forward), distorted by the format's own formula
(OpenCV's radial and tangential terms), scaled by fx, fy and shifted by the principal point.
Terms the format has not (decentering and affinity in Bundler, affinity in OpenMVG) are added
in postcal's camera-file convention (docs/form.md, the camera file) and given in camera.yaml.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml
from scipy.spatial.transform import Rotation

from postcal import simulation

F = 152.0  # mm: the camera constant of the simulated photos
D = np.diag([1.0, -1.0, -1.0])  # photogrammetric camera (y up, z back) <-> x right, y down, z forward


@dataclass(frozen=True)
class SimCamera:
    """A camera of the written block: f = fy s (mm), the pixel size s (mm), fx / fy, the
    principal point (px from the image centre), OpenCV's k1..k3 and p1, p2 (normalised), and
    decentering (mm^-1) and affinity that camera.yaml gives (postcal's convention)."""

    id: str
    f: float = F
    pixel: float = 0.01
    aspect: float = 1.0
    pp: tuple[float, float] = (0.0, 0.0)
    k: tuple[float, float, float] = (0.0, 0.0, 0.0)
    p: tuple[float, float] = (0.0, 0.0)
    yaml_p: tuple[float, float] = (0.0, 0.0)
    yaml_b: tuple[float, float] = (0.0, 0.0)
    size: tuple[int, int] = (23000, 23000)  # width, height px

    @property
    def fy(self) -> float:
        return self.f / self.pixel

    @property
    def fx(self) -> float:
        return self.aspect * self.fy

    @property
    def centre(self) -> tuple[float, float]:
        """The principal point in COLMAP's and OpenMVG's pixels (the corner at (0, 0))."""
        return self.size[0] / 2 + self.pp[0], self.size[1] / 2 + self.pp[1]

    def offsets(self, uv: np.ndarray) -> np.ndarray:
        """Pixel offsets (n, 2) from the principal point, y down, of normalised rays uv."""
        u, v = uv[:, 0], uv[:, 1]
        k1, k2, k3 = self.k
        p1, p2 = self.p
        r2 = u * u + v * v
        c = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
        ud = u * c + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)  # OpenCV's model
        vd = v * c + 2 * p2 * u * v + p1 * (r2 + 2 * v * v)
        x, y = self.f * ud, -self.f * vd  # mm, y up
        xi, yi = self.f * u, -self.f * v  # the ideal point, mm
        ri = xi * xi + yi * yi
        P1, P2 = self.yaml_p  # postcal: x += P1 (r^2 + 2 x^2) + 2 P2 x y, y += P2 (r^2 + 2 y^2) + 2 P1 x y
        x, y = x + P1 * (ri + 2 * xi * xi) + 2 * P2 * xi * yi, y + P2 * (ri + 2 * yi * yi) + 2 * P1 * xi * yi
        b1, b2 = self.yaml_b
        xm = self.aspect * x + b1 * x + b2 * y
        return np.column_stack([xm / self.pixel, -y / self.pixel])

    def yaml(self, keys: set[str]) -> dict[str, Any]:
        """Its ``keys`` of camera.yaml (given even where 0: a camera's keys replace those at the
        top of the file, and a key given replaces the file's value)."""
        out: dict[str, Any] = {"pixel_size": self.pixel}
        return out | {k: v for k, v in (("decentering", list(self.yaml_p)),
                                        ("affinity", list(self.yaml_b))) if k in keys}


@dataclass
class SimBlock:
    """A block simulated from photos, error-free, with the camera of each photo."""

    spec: simulation.SimSpec
    lay: Any
    photo: np.ndarray  # (n,) photo index of each observation
    point: np.ndarray  # (n,) point index
    xy: np.ndarray  # (n, 2) ideal image coordinates at F, mm
    cameras: list[SimCamera]
    camera_of: list[int]  # camera index of each photo
    points: list[int] = field(default_factory=list)  # the observed points, in file order

    @property
    def uv(self) -> np.ndarray:
        """Normalised rays (x right, y down) of every observation."""
        return np.column_stack([self.xy[:, 0] / F, -self.xy[:, 1] / F])

    def cam_from_world(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """R (world to camera, x right, y down, z forward) and t = -R C of photo i."""
        R = D @ self.lay.R[i].T
        return R, -R @ self.lay.C[i]

    def pixels(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The observations of photo i: their rows and pixel offsets from the principal point."""
        rows = np.flatnonzero(self.photo == i)
        return rows, self.cameras[self.camera_of[i]].offsets(self.uv[rows])

    def camera_yaml(self, path: Path, ids: list[str] | None = None) -> None:
        """camera.yaml: the first camera's keys at the top, every other camera's in cameras."""
        ids = ids or [c.id for c in self.cameras]
        keys = {k for c in self.cameras for k, v in (("decentering", c.yaml_p),
                                                     ("affinity", c.yaml_b)) if any(v)}
        first = self.cameras[0].yaml(keys)
        top = first | {"sd": 0.003}
        each = {i: c.yaml(keys) for i, c in zip(ids[1:], self.cameras[1:]) if c.yaml(keys) != first}
        path.write_text(yaml.safe_dump(top | ({"cameras": each} if each else {})))

    def csv_route(self, folder: Path) -> None:
        """measurements.csv (the ideal coordinates), centres.csv and camera.yaml (f = F) of the
        measurement-CSV route."""
        lay = self.lay
        pd.DataFrame({"photo": np.array(lay.photo_ids)[self.photo],
                      "point": np.array(lay.point_ids)[self.point],
                      "x": self.xy[:, 0], "y": self.xy[:, 1]}).to_csv(folder / "measurements.csv",
                                                                      index=False)
        pd.DataFrame({"photo": lay.photo_ids, "x": lay.C[:, 0], "y": lay.C[:, 1],
                      "z": lay.C[:, 2]}).to_csv(folder / "centres.csv", index=False)
        (folder / "camera_csv.yaml").write_text(yaml.safe_dump({"focal_length": F, "sd": 0.003}))


def sim_block(cameras: list[SimCamera], camera_of: Any = None, strips: int = 2,
              photos: int = 5, seed: int = 3) -> SimBlock:
    """The photos of a simulated block (no image errors) and each photo's camera:
    ``camera_of(i)`` the camera index of photo i (default: all the first)."""
    spec = simulation.SimSpec(seed=seed)
    spec = replace(spec, flight=replace(spec.flight, strips=strips, photos=photos))
    lay = simulation.photo_layout(spec, np.random.default_rng(seed))
    ip, jp, xy = simulation.photo_measurements(spec, lay)
    of = [camera_of(i) if camera_of else 0 for i in range(len(lay.photo_ids))]
    points = sorted(set(jp.tolist()))
    return SimBlock(spec, lay, ip, jp, xy, cameras, of, points)


def flight_times(block: SimBlock) -> dict[str, float]:
    """Capture times (s): 2 s between exposures, 90 s for each turn, in flight order."""
    order = [p for _, photos in simulation.flight_of(block.lay).strips for p in photos]
    strip_of = {p: s for s, (_, photos) in enumerate(simulation.flight_of(block.lay).strips)
                for p in photos}
    return {p: 1.8e9 + 2.0 * i + 90.0 * strip_of[p] for i, p in enumerate(order)}


# --- COLMAP (doc/format.rst; src/colmap/scene/reconstruction_io_binary.cc) --------------------


def _colmap_params(c: SimCamera) -> tuple[str, int, list[float]]:
    cx, cy = c.centre
    base = [c.fx, c.fy, cx, cy, c.k[0], c.k[1], c.p[0], c.p[1]]
    if c.k[2]:
        return "FULL_OPENCV", 6, base + [c.k[2], 0.0, 0.0, 0.0]
    return "OPENCV", 4, base


def _colmap_images(b: SimBlock):
    for i, name in enumerate(b.lay.photo_ids):
        R, t = b.cam_from_world(i)
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        rows, off = b.pixels(i)
        cx, cy = b.cameras[b.camera_of[i]].centre
        uv = off + [cx, cy]
        yield i, (w, x, y, z, *t), f"{name}.tif", uv, b.point[rows] + 1


def write_colmap_text(b: SimBlock, folder: Path, digits: int = 17) -> None:
    folder.mkdir(exist_ok=True)
    g = f"{{:.{digits}g}}"
    lines = ["# Camera list with one line of data per camera:"]
    for j, c in enumerate(b.cameras):
        model, _, params = _colmap_params(c)
        lines.append(f"{j + 1} {model} {c.size[0]} {c.size[1]} " + " ".join(g.format(v) for v in params))
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    out = ["# Image list with two lines of data per image:"]
    for i, pose, name, uv, pid in _colmap_images(b):
        out.append(f"{i + 1} " + " ".join(g.format(v) for v in pose) + f" {b.camera_of[i] + 1} {name}")
        out.append(" ".join(f"{g.format(u)} {g.format(v)} {p}" for (u, v), p in zip(uv, pid))
                   + " 10.5 20.5 -1")  # a point without a 3-D point
    (folder / "images.txt").write_text("\n".join(out) + "\n")
    P = b.lay.P
    pts = [f"{j + 1} {g.format(P[j, 0])} {g.format(P[j, 1])} {g.format(P[j, 2])} 128 128 128 0.5 1 0"
           for j in b.points]
    (folder / "points3D.txt").write_text("# 3D point list\n" + "\n".join(pts) + "\n")


def write_colmap_binary(b: SimBlock, folder: Path) -> None:
    folder.mkdir(exist_ok=True)
    data = [struct.pack("<Q", len(b.cameras))]
    for j, c in enumerate(b.cameras):
        _, model_id, params = _colmap_params(c)
        data.append(struct.pack("<IiQQ", j + 1, model_id, *c.size)
                    + struct.pack(f"<{len(params)}d", *params))
    (folder / "cameras.bin").write_bytes(b"".join(data))
    data = [struct.pack("<Q", len(b.lay.photo_ids))]
    for i, pose, name, uv, pid in _colmap_images(b):
        data.append(struct.pack("<I7dI", i + 1, *pose, b.camera_of[i] + 1) + name.encode() + b"\0")
        data.append(struct.pack("<Q", len(uv) + 1))
        for (u, v), p in zip(uv, pid):
            data.append(struct.pack("<ddQ", u, v, int(p)))
        data.append(struct.pack("<ddQ", 10.5, 20.5, 2 ** 64 - 1))  # no 3-D point
    (folder / "images.bin").write_bytes(b"".join(data))
    data = [struct.pack("<Q", len(b.points))]
    for j in b.points:
        track = [(i + 1, 0) for i in sorted(set(b.photo[b.point == j].tolist()))]
        data.append(struct.pack("<Q3d3Bd", j + 1, *b.lay.P[j], 128, 128, 128, 0.5)
                    + struct.pack("<Q", len(track))
                    + b"".join(struct.pack("<II", *t) for t in track))
    (folder / "points3D.bin").write_bytes(b"".join(data))


def colmap_ids(b: SimBlock) -> dict[str, str]:
    return {b.lay.point_ids[j]: str(j + 1) for j in b.points}


# --- OpenSfM (doc/source/dataset.rst; opensfm/io.py, src/geometry) ---------------------------


def write_opensfm(b: SimBlock, folder: Path, times: dict[str, float] | None = None,
                  gnss: bool = True) -> None:
    folder.mkdir(exist_ok=True)
    cameras = {}
    for c in b.cameras:
        S = max(c.size)
        cameras[c.id] = {"projection_type": "brown", "width": c.size[0], "height": c.size[1],
                         "focal_x": c.fx / S, "focal_y": c.fy / S, "c_x": c.pp[0] / S,
                         "c_y": c.pp[1] / S, "k1": c.k[0], "k2": c.k[1], "k3": c.k[2],
                         "p1": c.p[0], "p2": c.p[1]}
    shots, rows = {}, ["OPENSFM_TRACKS_VERSION_v2"]
    rng = np.random.default_rng(1)
    for i, name in enumerate(b.lay.photo_ids):
        R, t = b.cam_from_world(i)
        c = b.cameras[b.camera_of[i]]
        shot: dict[str, Any] = {"camera": c.id, "rotation": list(Rotation.from_matrix(R).as_rotvec()),
                                "translation": list(t), "orientation": 1}
        if times:
            shot["capture_time"] = times[name]
        if gnss:
            shot["gps_position"] = list(b.lay.C[i] + rng.normal(0, 2.0, 3))
            shot["gps_dop"] = 2.0
        shots[f"{name}.JPG"] = shot
        obs, off = b.pixels(i)
        S = max(c.size)
        xn = (off + np.array(c.pp)) / S  # normalised: from the image centre, by max(w, h)
        for (x, y), j in zip(xn, b.point[obs]):
            rows.append(f"{name}.JPG\t{b.lay.point_ids[j]}\t{j}\t{float(x)!r}\t{float(y)!r}\t0.001\t1\t2\t3\t-1\t-1")
        rows.append(f"{name}.JPG\tuntriangulated_{i}\t9999\t0.1\t0.1\t0.001\t1\t2\t3\t-1\t-1")
    points = {b.lay.point_ids[j]: {"coordinates": list(b.lay.P[j]), "color": [1.0, 2.0, 3.0]}
              for j in b.points}
    doc = [{"cameras": cameras, "shots": shots, "points": points, "biases": {},
            "reference_lla": {"latitude": 46.0, "longitude": 7.0, "altitude": 400.0}}]
    (folder / "reconstruction.json").write_text(json.dumps(doc, indent=1))
    (folder / "tracks.csv").write_text("\n".join(rows) + "\n")


# --- Bundler v0.3 (Bundler's manual, "Output format") ----------------------------------------


def write_bundler(b: SimBlock, folder: Path, name: str = "bundle.out") -> dict[str, str]:
    """bundle.out and list.txt; returns point id -> Bundler's point index."""
    folder.mkdir(exist_ok=True)
    lines = ["# Bundle file v0.3", f"{len(b.lay.photo_ids)} {len(b.points)}"]
    for i in range(len(b.lay.photo_ids)):
        c = b.cameras[b.camera_of[i]]
        Rb = b.lay.R[i].T  # world -> Bundler's camera (x right, y up, z back): photogrammetric
        t = -Rb @ b.lay.C[i]
        lines.append(f"{float(c.fy)!r} {float(c.k[0])!r} {float(c.k[1])!r}")
        lines += [" ".join(repr(float(v)) for v in row) for row in Rb]
        lines.append(" ".join(repr(float(v)) for v in t))
    index = {}
    for k, j in enumerate(b.points):
        index[b.lay.point_ids[j]] = str(k)
        lines.append(" ".join(repr(float(v)) for v in b.lay.P[j]))
        lines.append("128 128 128")
        views = []
        for i in sorted(set(b.photo[b.point == j].tolist())):
            rows, off = b.pixels(i)
            o = off[b.point[rows] == j][0]
            views.append(f"{i} {k} {float(o[0])!r} {float(-o[1])!r}")  # from the image centre, y up
        lines.append(f"{len(views)} " + " ".join(views))
    (folder / name).write_text("\n".join(lines) + "\n")
    (folder / name.replace("bundle", "list").replace(".out", ".txt")).write_text(
        "\n".join(f"images/{p}.jpg 0 {b.cameras[b.camera_of[i]].fy!r}"
                  for i, p in enumerate(b.lay.photo_ids)) + "\n")
    return index


def bundler_camera_ids(b: SimBlock) -> list[str]:
    """postcal's camera ids of Bundler's cameras: the first photo of each camera."""
    return [b.lay.photo_ids[b.camera_of.index(j)] for j in range(len(b.cameras))]


# --- OpenMVG (sfm_data_io_cereal.cpp and cereal's JSON archive) --------------------------------


def write_openmvg(b: SimBlock, folder: Path, priors: bool = True) -> dict[str, str]:
    """sfm_data.json; returns point id -> landmark key."""
    folder.mkdir(exist_ok=True)
    msb = 0x80000000
    pointer = iter(range(1, 10 ** 6))
    views = []
    for i, name in enumerate(b.lay.photo_ids):
        c = b.cameras[b.camera_of[i]]
        data = {"local_path": "", "filename": f"{name}.JPG", "width": c.size[0],
                "height": c.size[1], "id_view": 10 + i, "id_intrinsic": b.camera_of[i],
                "id_pose": 100 + i}
        if priors:  # a view_priors with the GNSS centre: type 1 named on its first use
            data |= {"use_pose_center_prior": True, "center_weight": [1.0, 1.0, 1.0],
                     "center": list(b.lay.C[i] + 0.5)}
            poly = {"polymorphic_id": msb | 1, "polymorphic_name": "view_priors"} if i == 0 \
                else {"polymorphic_id": 1}
        else:
            poly = {"polymorphic_id": 0x40000000}
        views.append({"key": 10 + i, "value": poly | {"ptr_wrapper": {"id": msb | next(pointer),
                                                                       "data": data}}})
    intrinsics, named = [], {}
    for j, c in enumerate(b.cameras):
        kind = "pinhole_brown_t2"
        if kind in named:
            poly = {"polymorphic_id": named[kind]}
        else:
            named[kind] = len(named) + 1 + (1 if priors else 0)
            poly = {"polymorphic_id": msb | named[kind], "polymorphic_name": kind}
        cx, cy = c.centre
        data = {"width": c.size[0], "height": c.size[1], "focal_length": c.fy,
                "principal_point": [cx, cy], "disto_t2": [c.k[0], c.k[1], c.k[2], c.p[0], c.p[1]]}
        intrinsics.append({"key": j, "value": poly | {"ptr_wrapper": {"id": msb | next(pointer),
                                                                       "data": data}}})
    extrinsics = []
    for i in range(len(b.lay.photo_ids)):
        R, _ = b.cam_from_world(i)
        extrinsics.append({"key": 100 + i, "value": {"rotation": R.tolist(),
                                                       "center": list(b.lay.C[i])}})
    structure, index = [], {}
    for k, j in enumerate(b.points):
        index[b.lay.point_ids[j]] = str(1000 + k)
        obs = []
        for i in sorted(set(b.photo[b.point == j].tolist())):
            rows, off = b.pixels(i)
            o = off[b.point[rows] == j][0] + b.cameras[b.camera_of[i]].centre
            obs.append({"key": 10 + i, "value": {"id_feat": k, "x": [float(o[0]), float(o[1])]}})
        structure.append({"key": 1000 + k, "value": {"X": list(b.lay.P[j]), "observations": obs}})
    doc = {"sfm_data_version": "0.3", "root_path": "/images", "views": views,
           "intrinsics": intrinsics, "extrinsics": extrinsics, "structure": structure,
           "control_points": []}
    (folder / "sfm_data.json").write_text(json.dumps(doc, indent=1))
    return index
