"""Reader of a COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``) for
``postcal form``.

Mapping (see docs/form.md):

- ``cameras.txt`` ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS``: models SIMPLE_PINHOLE (f, cx, cy),
  PINHOLE (fx, fy, cx, cy; fx = fy needed), SIMPLE_RADIAL (f, cx, cy, k), RADIAL
  (f, cx, cy, k1, k2), OPENCV (fx, fy, cx, cy, k1, k2, p1, p2; p1 = p2 = 0 needed).  In mm
  with the pixel size s (camera file): focal length f s; principal point (0, 0) (the image
  coordinates are reduced to cx, cy); radial k1 / (f s)^2, k2 / (f s)^4 (COLMAP's coefficients
  act on the normalised radius r / f).
- ``images.txt``, two lines per image: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` then
  ``X Y POINT3D_ID`` triples.  Photo id: NAME without its extension.  Image measurement of
  every triple with POINT3D_ID >= 0: x = (X - cx) s, y = -(Y - cy) s in mm (COLMAP's y points
  down, the photogrammetric y up).  Approximate projection centre C = -R^T t, R the rotation
  of the unit quaternion (QW, QX, QY, QZ) (world to camera); ground up: the mean viewing
  direction reversed, -mean(R^T e_z).
- ``points3D.txt`` ``POINT3D_ID X Y Z R G B ERROR TRACK``: the point ids; every POINT3D_ID of
  images.txt must be one of them.  Point id in block.csv: the POINT3D_ID.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..core.block import listing
from ..errors import InputError
from ..formation.camera import InteriorOrientation, camera_from_mapping, camera_range
from ..formation.inputs import Flight, Measurements, check_measurements, strips_from_positions

SUPPORTED = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}


def _lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of the lines that are not comments."""
    if not path.is_file():
        raise InputError(f"{path}: no such file; a COLMAP text model is a folder with "
                         "cameras.txt, images.txt and points3D.txt (File > Export model as text)")
    try:
        text = path.read_text(encoding="utf-8-sig")  # a byte-order mark is not part of line 1
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text: {exc}") from None
    if "\x00" in text:
        line = text.count("\n", 0, text.index("\x00")) + 1
        raise InputError(f"{path}: line {line}: the file holds a NUL byte: a binary file, not "
                         "COLMAP's text export")
    return [(i + 1, line.rstrip("\r")) for i, line in enumerate(text.split("\n"))
            if not line.lstrip().startswith("#")]


def _floats(fields: list[str], path: Path, line: int, what: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in fields])
    except ValueError:
        raise InputError(f"{path}: line {line}: {what} must be numbers, found "
                         f"{' '.join(fields)[:80]!r}; the file must be COLMAP's text export"
                         ) from None
    if not np.isfinite(values).all():
        raise InputError(f"{path}: line {line}: {what} must be finite numbers")
    return values


def _int(text: str, path: Path, line: int, what: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise InputError(f"{path}: line {line}: {what} must be a whole number, not {text!r}; "
                         "the file must be COLMAP's text export") from None


def read_cameras(path: Path, pixel_size: float) -> dict[int, tuple[InteriorOrientation, np.ndarray]]:
    """Camera id -> (InteriorOrientation in mm, principal point (cx, cy) in pixels)."""
    out = {}
    for line, text in _lines(path):
        f = text.split()
        if not f:
            continue
        if len(f) < 4:
            raise InputError(f"{path}: line {line}: a camera line is CAMERA_ID MODEL WIDTH HEIGHT "
                             f"PARAMS, found {text[:80]!r}")
        cid, model = _int(f[0], path, line, "CAMERA_ID"), f[1]
        if model not in SUPPORTED:
            raise InputError(f"{path}: line {line}: camera model {model} is not supported; "
                             f"postcal form reads {', '.join(SUPPORTED)} (radial distortion "
                             "only): undistort the images in COLMAP or use a supported model")
        p = _floats(f[4:], path, line, f"the {model} parameters")
        if p.size != SUPPORTED[model]:
            raise InputError(f"{path}: line {line}: {model} has {SUPPORTED[model]} parameters, "
                             f"found {p.size}")
        if model in ("PINHOLE", "OPENCV"):
            fx, fy, cx, cy = p[:4]
            if abs(fx - fy) > 1e-6 * fx:
                raise InputError(f"{path}: line {line}: fx {fx} differs from fy {fy}; postcal "
                                 "form needs square pixels (one focal length)")
            fpx, k = fx, p[4:6] if model == "OPENCV" else np.zeros(2)
            if model == "OPENCV" and np.any(p[6:8] != 0):
                raise InputError(f"{path}: line {line}: tangential distortion p1, p2 is not "
                                 "supported; undistort the images or use a radial model")
        else:
            fpx, cx, cy = p[:3]
            k = np.append(p[3:], np.zeros(2))[:2]
        if not fpx > 0:
            raise InputError(f"{path}: line {line}: the focal length must be positive")
        fmm = fpx * pixel_size
        lo, hi = camera_range("focal_length")
        if not lo <= fmm <= hi:
            raise InputError(f"{path}: line {line}: the focal length {fpx:g} px times the pixel "
                             f"size {pixel_size:g} mm is {fmm:g} mm, outside {lo:g} to {hi:g} mm; "
                             "check pixel_size (mm) in the camera file")
        cam = InteriorOrientation(str(path), float(fmm), (0.0, 0.0),
                     (float(k[0] / fmm ** 2), float(k[1] / fmm ** 4), 0.0), None, pixel_size)
        out[cid] = (cam, np.array([cx, cy]))
    if not out:
        raise InputError(f"{path}: no camera; the file must be COLMAP's text export")
    return out


def _unit(q: np.ndarray) -> np.ndarray:
    """``q / |q|`` without overflow or underflow of the squares (a quaternion of 1e160)."""
    scaled = q / np.abs(q).max()
    out: np.ndarray = scaled / np.linalg.norm(scaled)
    return out


def _rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = _unit(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def read_points3d(path: Path) -> set[int]:
    ids: dict[int, int] = {}
    for line, text in _lines(path):
        f = text.split()
        if not f:
            continue
        if len(f) < 8:
            raise InputError(f"{path}: line {line}: a point line is POINT3D_ID X Y Z R G B ERROR "
                             f"TRACK, found {text[:80]!r}")
        pid = _int(f[0], path, line, "POINT3D_ID")
        if pid in ids:
            raise InputError(f"{path}: line {line}: POINT3D_ID {pid} is also on line {ids[pid]}; "
                             "each point is listed once (export the model again)")
        ids[pid] = line
    return set(ids)


def read_colmap(folder: str | os.PathLike[str], camera: Mapping[str, Any] | None = None,
                camera_source: str = "camera.yaml",
                find_strips: bool = True) -> tuple[Measurements, InteriorOrientation, Flight]:
    """Read a COLMAP text model: the measurements (mm), the camera and the approximate
    projection centres (strips found from them, see :func:`postcal.formation.inputs.strips_from_positions`).

    ``camera`` (the mapping of camera.yaml) gives the pixel size (mm), required, and optionally
    the sd of an image coordinate (mm) and overrides of focal_length, principal_point and radial
    (mm) of cameras.txt.  ``find_strips=False``: the strips are given (``--strips``), the
    flight's strips are left empty.
    """
    root = Path(folder)
    if camera is not None and not isinstance(camera, Mapping):
        raise InputError(f"{camera_source}: the camera file must be a mapping of keys (e.g. "
                         f"'pixel_size: 0.012'), not {type(camera).__name__} {camera!r:.60}")
    camera = dict(camera or {})
    size = camera_from_mapping(camera, camera_source, require_focal=False).pixel_size
    if size is None:
        raise InputError(f"{root}: a COLMAP model is in pixels: give the pixel size in mm in the "
                         "camera file (--camera camera.yaml with 'pixel_size: 0.012')")
    s = float(size)
    cams = read_cameras(root / "cameras.txt", s)
    known_points = read_points3d(root / "points3D.txt")
    path = root / "images.txt"
    lines = _lines(path)
    names: dict[str, Any]
    photo, point, xy, row_line, names, centres, views, used_cams = [], [], [], [], {}, {}, [], set()
    image_ids: dict[int, int] = {}
    i = 0
    while i < len(lines):
        line, text = lines[i]
        f = text.split()
        if not f:
            i += 1
            continue
        if len(f) < 10:
            raise InputError(f"{path}: line {line}: an image line is IMAGE_ID QW QX QY QZ TX TY TZ "
                             f"CAMERA_ID NAME, found {text[:80]!r}")
        image_id = _int(f[0], path, line, "IMAGE_ID")
        if image_id in image_ids:
            raise InputError(f"{path}: line {line}: IMAGE_ID {image_id} is also on line "
                             f"{image_ids[image_id]}; each image is listed once (export the model "
                             "again)")
        image_ids[image_id] = line
        pose = _floats(f[1:8], path, line, "QW QX QY QZ TX TY TZ")
        if not np.abs(pose[:4]).max() > 1e-6:
            raise InputError(f"{path}: line {line}: the quaternion QW QX QY QZ of image "
                             f"{' '.join(f[9:])} is zero; the file must be COLMAP's text export "
                             "of a reconstructed model")
        cid = _int(f[8], path, line, "CAMERA_ID")
        if cid not in cams:
            raise InputError(f"{path}: line {line}: camera {cid} is not in cameras.txt")
        used_cams.add(cid)
        name = " ".join(f[9:])
        pid = Path(name).stem if Path(name).suffix else name
        if pid in names:
            raise InputError(f"{path}: line {line}: image {name} has the photo id {pid} of the "
                             f"image on line {names[pid]}; photo ids (names without extension) "
                             "must be unique")
        names[pid] = line
        R = _rotation(pose[:4])
        centres[pid] = -R.T @ pose[4:]
        views.append(R[2])
        pline, ptext = lines[i + 1] if i + 1 < len(lines) else (line + 1, "")
        obs = ptext.split()
        if len(obs) % 3:
            raise InputError(f"{path}: line {pline}: the point line of image {name} must hold "
                             f"X Y POINT3D_ID triples; it has {len(obs)} fields")
        if obs:
            t = _floats(obs, path, pline, "X Y POINT3D_ID").reshape(-1, 3)
            keep = t[:, 2] >= 0
            ids = t[keep, 2].astype(np.int64)
            unknown = sorted(set(ids.tolist()) - known_points)
            if unknown:
                raise InputError(f"{path}: line {pline}: point {listing(unknown)} of image {name} "
                                 "is not in points3D.txt; export the whole model again (the "
                                 "files do not belong together)")
            cx, cy = cams[cid][1]
            uv = t[keep, :2]
            xy.append(np.column_stack([(uv[:, 0] - cx) * s, -(uv[:, 1] - cy) * s]))
            photo += [pid] * ids.size
            point += [str(v) for v in ids]
            row_line += [pline] * ids.size
        i += 2
    if not names:
        raise InputError(f"{path}: no image; the file must be COLMAP's text export")
    if len(used_cams) > 1:
        raise InputError(f"{path}: the images use cameras {listing(sorted(used_cams))}; postcal "
                         "form handles one camera: form each camera's photos separately")
    cam = camera_from_mapping(camera, camera_source, base=cams[used_cams.pop()][0])
    meas = Measurements(str(path), np.array(photo, dtype=object), np.array(point, dtype=object),
                        np.vstack(xy) if xy else np.zeros((0, 2)), np.full(len(photo), np.nan),
                        np.array(row_line))
    if not len(photo):
        raise InputError(f"{path}: no image point has a 3-D point (POINT3D_ID >= 0)")
    check_measurements(meas)
    up = -np.mean(views, axis=0)
    up /= np.linalg.norm(up)
    strips = strips_from_positions(centres, f"positions of {path}") if find_strips else ()
    flight = Flight(f"positions of {path}", strips, centres, tuple(up.tolist()), inferred=True)
    return meas, cam, flight
