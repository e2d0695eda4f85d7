"""Reader of an OpenSfM reconstruction (``reconstruction.json`` + ``tracks.csv``), what
OpenDroneMap writes (its project's ``opensfm/`` folder), for ``postcal form``.

The layout is OpenSfM's documentation (doc/source/dataset.rst, "Reconstruction file format";
doc/source/cam_coord_system.rst) and its reader and writer (opensfm/io.py,
opensfm/src/map/src/tracks_manager.cc, opensfm/src/geometry: camera.cc,
camera_distortions_functions.h, transformations_functions.h):

- ``reconstruction.json``: a list of reconstructions, the largest first; the first is read.
  Its ``cameras`` map a camera id to ``projection_type`` and parameters, ``shots`` map an image
  name to ``camera``, ``rotation`` (angle-axis, world to camera; camera x right, y down, z
  forward), ``translation`` (x_cam = R X + t), and optionally ``capture_time`` (UNIX seconds)
  and ``gps_position`` (the reconstruction's frame); ``points`` map a track id to its
  coordinates.
- ``tracks.csv``: a first line ``OPENSFM_TRACKS_VERSION_v<n>`` (none: version 0), then one
  tab-separated line per observation: image, track id, feature id, x, y (version 1 and 2: then
  the feature size), colour (version 2: then segmentation and instance): 8, 9 or 11 fields.
  x, y are normalised image coordinates: (pixel + 0.5 - width / 2) / max(width, height),
  y down.  Every observation of a shot of the reconstruction and a track that is one of its
  points is a measurement.

Camera models, each in normalised units (``S = max(width, height)`` pixels, so that
u = x S is in pixels): ``perspective`` (focal, k1, k2: x = focal d(r) X/Z), ``brown``
(focal_x, focal_y, c_x, c_y, k1, k2, k3, p1, p2: x = focal_x x_d + c_x, y = focal_y y_d + c_y
with OpenCV's radial and tangential distortion), ``simple_radial`` (focal_x, focal_y, c_x, c_y,
k1), ``radial`` (... k1, k2): OpenCV's model with fx = focal_x S, fy = focal_y S, cx = c_x S,
cy = c_y S.  ``fisheye``, ``fisheye_opencv``, ``fisheye62``, ``fisheye624``, ``dual`` and the
spherical types are refused with the reason.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..core.rotations import rodrigues
from ..errors import InputError
from .sfm import PixelCamera, Reconstruction, centre_of, finite, load_json, photo_id, position, read_text

log = logging.getLogger("postcal")

TRACKS_HEADER = "OPENSFM_TRACKS_VERSION_v"
TRACK_FIELDS = {0: 8, 1: 9, 2: 11}  # fields of a line of tracks.csv by version
FISHEYE = ("a fisheye model: its image radius grows with the angle of the ray (r = f theta), "
           "where postcal's camera is central perspective (r = f tan theta); undistort the "
           "images (opensfm undistort) and form the undistorted reconstruction")
REFUSED = {"fisheye": FISHEYE, "fisheye_opencv": FISHEYE, "fisheye62": FISHEYE,
           "fisheye624": FISHEYE,
           "dual": "a blend of a perspective and a fisheye projection, not central perspective",
           "spherical": "a spherical panorama, not a central-perspective photo",
           "equirectangular": "a spherical panorama, not a central-perspective photo"}
WHAT = "OpenSfM's reconstruction.json"


def _number(obj: dict[str, Any], key: str, where: str, default: float | None = None) -> float:
    value = obj.get(key, default)
    if value is None:
        raise InputError(f"{where}: {key} is missing")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{where}: {key} must be a number, not {value!r:.40}")
    return float(finite(value, where, key))


def _mapping(obj: Any, key: str, where: str) -> dict[str, Any]:
    value = obj.get(key) if isinstance(obj, dict) else None
    if not isinstance(value, dict):
        raise InputError(f"{where}: {key} must be a mapping (of ids to objects); the file must "
                         f"be {WHAT}")
    return value


def _camera(cid: str, obj: Any, where: str) -> PixelCamera:
    if not isinstance(obj, dict):
        raise InputError(f"{where}: a camera must be an object")
    kind = obj.get("projection_type", "perspective")
    if kind in REFUSED:
        return PixelCamera(cid, str(kind), where, refused=REFUSED[str(kind)])
    if kind not in ("perspective", "brown", "simple_radial", "radial"):
        raise InputError(f"{where}: projection_type {kind!r} is not one of OpenSfM's "
                         "(perspective, brown, simple_radial, radial, fisheye, ...)")
    width, height = _number(obj, "width", where), _number(obj, "height", where)
    if not (width >= 1 and height >= 1):
        raise InputError(f"{where}: width and height (pixels) must be positive: the normalised "
                         "coordinates are in units of the larger")
    S = max(width, height)
    k = [_number(obj, n, where, 0.0) for n in ("k1", "k2", "k3")]
    if kind == "perspective":
        f = _number(obj, "focal", where) * S
        return PixelCamera(cid, kind, where, f, f, 0.0, 0.0, (k[0], k[1], 0.0))
    fx, fy = _number(obj, "focal_x", where) * S, _number(obj, "focal_y", where) * S
    cx, cy = _number(obj, "c_x", where, 0.0) * S, _number(obj, "c_y", where, 0.0) * S
    if kind == "simple_radial":
        return PixelCamera(cid, kind, where, fx, fy, cx, cy, (k[0], 0.0, 0.0))
    if kind == "radial":
        return PixelCamera(cid, kind, where, fx, fy, cx, cy, (k[0], k[1], 0.0))
    p = (_number(obj, "p1", where, 0.0), _number(obj, "p2", where, 0.0))
    return PixelCamera(cid, kind, where, fx, fy, cx, cy, (k[0], k[1], k[2]), p)


def _scale(obj: dict[str, Any]) -> float:
    return float(max(obj["width"], obj["height"]))


def _tracks(path: Path) -> pd.DataFrame:
    """image, track, x, y and the line of every observation of tracks.csv."""
    text = read_text(path, "OpenSfM's tracks.csv")
    first, _, rest = text.partition("\n")
    version, skip = 0, 0
    if first.startswith(TRACKS_HEADER):
        try:
            version = int(first[len(TRACKS_HEADER):].strip())
        except ValueError:
            version = -1
        skip = 1
        text = rest
    if version not in TRACK_FIELDS:
        raise InputError(f"{path}: line 1: {first[:60]!r}: a tracks file of an unknown version; "
                         f"postcal reads versions {', '.join(map(str, TRACK_FIELDS))} "
                         "(OPENSFM_TRACKS_VERSION_v2 or none)")
    n = TRACK_FIELDS[version]
    lines = [line.rstrip("\r") for line in text.split("\n")]
    used = np.flatnonzero([bool(line.strip()) for line in lines])
    width = np.array([lines[i].count("\t") + 1 for i in used], dtype=int)
    bad = np.flatnonzero(width != n)
    if bad.size:
        raise InputError(f"{path}: line {used[bad[0]] + 1 + skip}: {width[bad[0]]} tab-separated "
                         f"fields, a line of version {version} has {n}; the file must be "
                         "OpenSfM's tracks.csv")
    if not used.size:
        raise InputError(f"{path}: no observation; the file must be OpenSfM's tracks.csv")
    table = pd.read_csv(io.StringIO("\n".join(lines[i] for i in used)), sep="\t", header=None,
                        usecols=[0, 1, 3, 4], names=range(n), dtype=str,
                        keep_default_na=False, quoting=3, skip_blank_lines=False,
                        lineterminator="\n")  # a CR inside a line is text, not a line end
    table.columns = ["image", "track", "x", "y"]
    table["line"] = used + 1 + skip
    return table


def read_opensfm(reconstruction: str | Path, tracks: str | Path) -> Reconstruction:
    """Read an OpenSfM reconstruction: the first of ``reconstruction.json`` and its
    observations in ``tracks.csv`` (see the module docstring)."""
    path, tpath = Path(reconstruction), Path(tracks)
    doc = load_json(path, WHAT)
    if not isinstance(doc, list) or not doc or not isinstance(doc[0], dict):
        raise InputError(f"{path}: the file must be {WHAT}: a list of reconstructions")
    if len(doc) > 1:
        log.warning("%s: %d reconstructions; the first (the largest) is read, the photos of the "
                    "others are not used", path, len(doc))
    rec = doc[0]
    cameras_json = _mapping(rec, "cameras", f"{path}: reconstruction 1")
    cams = {str(c): _camera(str(c), v, f"{path}: camera {c}") for c, v in cameras_json.items()}
    shots = _mapping(rec, "shots", f"{path}: reconstruction 1")
    points = _mapping(rec, "points", f"{path}: reconstruction 1")
    names, photo, camera_of, rotation, centre = [], [], [], [], []
    times: dict[str, float] = {}
    gnss: dict[str, np.ndarray] = {}
    seen: dict[str, str] = {}
    for name, shot in shots.items():
        where = f"{path}: shot {name}"
        if not isinstance(shot, dict):
            raise InputError(f"{where}: a shot must be an object")
        cid = str(shot.get("camera"))
        if cid not in cams:
            raise InputError(f"{where}: camera {cid} is not in the reconstruction's cameras")
        pid = photo_id(str(name))
        if pid in seen:
            raise InputError(f"{where}: the photo id {pid} (the name without extension) is also "
                             f"that of shot {seen[pid]}; photo ids must be unique")
        seen[pid] = str(name)
        r = finite(shot.get("rotation"), where, "rotation (3 numbers)")
        t = finite(shot.get("translation", [0.0, 0.0, 0.0]), where, "translation (3 numbers)")
        if r.shape != (3,) or t.shape != (3,):
            raise InputError(f"{where}: rotation and translation must be 3 numbers each")
        if not np.abs(r).max() <= 100.0:  # rad: OpenSfM writes angles up to pi
            raise InputError(f"{where}: rotation {r.tolist()} is not an angle-axis vector (rad)")
        R = rodrigues(r)[0]
        names.append(str(name))
        photo.append(pid)
        camera_of.append(cid)
        rotation.append(R)
        centre.append(centre_of(R, t, where))
        if shot.get("capture_time") is not None:
            times[pid] = _number(shot, "capture_time", where)
            if not abs(times[pid]) <= 1e11:  # UNIX seconds: 1e11 s is the year 5138
                raise InputError(f"{where}: capture_time {times[pid]:g} is not UNIX seconds")
        if shot.get("gps_position") is not None:
            g = finite(shot["gps_position"], where, "gps_position (3 numbers)")
            if g.shape == (3,):
                gnss[pid] = position(g, where, "gps_position")
    if not photo:
        raise InputError(f"{path}: the first reconstruction has no shot")
    table = _tracks(tpath)
    index = {n: i for i, n in enumerate(names)}
    keep = table["image"].isin(index).to_numpy() & table["track"].isin(points).to_numpy()
    table = table[keep]
    if table.empty:
        raise InputError(f"{tpath}: no observation of a shot and a point of {path}; the two "
                         "files must be of the same OpenSfM reconstruction")
    xy = np.column_stack([pd.to_numeric(table[c], errors="coerce").to_numpy(dtype=float)
                          for c in ("x", "y")])
    bad = ~np.isfinite(xy).all(axis=1)
    if bad.any():
        raise InputError(f"{tpath}: line {table['line'].to_numpy()[bad][0]}: x, y must be finite "
                         "numbers; the file must be OpenSfM's tracks.csv")
    shot_of = table["image"].map(index).to_numpy(dtype=int)
    S = np.array([_scale(cameras_json[c]) if cams[c].refused == "" else 1.0 for c in camera_of])
    return Reconstruction(str(path), cams, tuple(photo), tuple(camera_of), np.array(rotation),
                          np.array(centre), str(tpath), shot_of,
                          table["track"].to_numpy(dtype=object), xy * S[shot_of, None],
                          table["line"].to_numpy(), times=times, gnss=gnss)
