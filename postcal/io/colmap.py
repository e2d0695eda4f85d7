"""Reader of a COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``) for
``postcal form``, and COLMAP's camera models, which the binary reader (:mod:`.colmap_binary`)
shares.

The layout is COLMAP's documentation of its output format (doc/format.rst, "Output Format") and
its writer (src/colmap/scene/reconstruction_io_text.cc):

- ``cameras.txt`` ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS``: the parameters in the order of the
  model (:data:`MODELS`, src/colmap/sensor/models.h).  SIMPLE_PINHOLE (f, cx, cy), PINHOLE
  (fx, fy, cx, cy), SIMPLE_RADIAL (f, cx, cy, k), RADIAL (f, cx, cy, k1, k2), OPENCV (fx, fy,
  cx, cy, k1, k2, p1, p2) and FULL_OPENCV with k4 = k5 = k6 = 0 are OpenCV's model
  (:func:`postcal.formation.camera.opencv_camera`); the fisheye, FOV, division, EUCM and
  equirectangular models are refused with the reason.
- ``images.txt``, two lines per image: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` then
  ``X Y POINT3D_ID`` triples.  Photo id: NAME without its extension.  The pose is world to
  camera, R of the Hamilton unit quaternion (QW, QX, QY, QZ), the camera's x right, y down, z
  forward; the projection centre C = -R^T t.  Every triple with POINT3D_ID >= 0 is an
  observation in pixels (the upper left image corner at (0, 0)).
- ``points3D.txt`` ``POINT3D_ID X Y Z R G B ERROR TRACK``: the point ids; every POINT3D_ID of
  images.txt must be one of them.  Point id in block.csv: the POINT3D_ID.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.block import listing
from ..errors import InputError
from .sfm import PixelCamera, Reconstruction, centre_of, finite, photo_id, read_text

FISHEYE = ("a fisheye model: its image radius grows with the angle of the ray (equidistant, "
           "r = f theta), where postcal's camera is central perspective (r = f tan theta); "
           "undistort the images in COLMAP (colmap image_undistorter) and form the undistorted "
           "model")
# COLMAP's camera models: id -> (name, number of parameters, why refused or "")
MODELS: dict[int, tuple[str, int, str]] = {
    0: ("SIMPLE_PINHOLE", 3, ""), 1: ("PINHOLE", 4, ""), 2: ("SIMPLE_RADIAL", 4, ""),
    3: ("RADIAL", 5, ""), 4: ("OPENCV", 8, ""), 5: ("OPENCV_FISHEYE", 8, FISHEYE),
    6: ("FULL_OPENCV", 12, ""),
    7: ("FOV", 5, "the FOV model's distortion is an arctangent of the radius, not a polynomial; "
                  "undistort the images in COLMAP"),
    8: ("SIMPLE_RADIAL_FISHEYE", 4, FISHEYE), 9: ("RADIAL_FISHEYE", 5, FISHEYE),
    10: ("THIN_PRISM_FISHEYE", 12, FISHEYE), 11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16, FISHEYE),
    12: ("SIMPLE_DIVISION", 4, "the division model divides the distorted radius "
                               "(r = r_d / (1 + k r_d^2)), where postcal's polynomial distorts "
                               "the true one; undistort the images in COLMAP"),
    13: ("DIVISION", 5, "the division model divides the distorted radius (r = r_d / (1 + k "
                        "r_d^2)), where postcal's polynomial distorts the true one; undistort "
                        "the images in COLMAP"),
    14: ("SIMPLE_FISHEYE", 3, FISHEYE), 15: ("FISHEYE", 4, FISHEYE),
    16: ("EUCM", 6, "the enhanced unified camera model is for fisheye and catadioptric images, "
                    "not central perspective; undistort the images in COLMAP"),
    17: ("EQUIRECTANGULAR", 2, "a spherical panorama, not a central-perspective photo"),
}
BY_NAME = {name: mid for mid, (name, _, _) in MODELS.items()}
INVALID_POINT = 2 ** 64 - 1  # kInvalidPoint3DId, written -1 in the text files


def pixel_camera(cid: str, model: str, params: np.ndarray, where: str) -> PixelCamera:
    """A COLMAP camera (its model's name and parameters, px) as OpenCV's model."""
    name, count, refused = MODELS[BY_NAME[model]]
    if refused:
        return PixelCamera(cid, name, where, refused=refused)
    if params.size != count:
        raise InputError(f"{where}: {name} has {count} parameters, found {params.size}")
    p = [float(v) for v in params]
    if name in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        f, cx, cy = p[:3]
        k = (p[3:] + [0.0, 0.0])[:2]
        return PixelCamera(cid, name, where, f, f, cx, cy, (k[0], k[1], 0.0))
    fx, fy, cx, cy = p[:4]
    if name == "PINHOLE":
        return PixelCamera(cid, name, where, fx, fy, cx, cy)
    k1, k2, p1, p2 = p[4:8]
    k3 = p[8] if name == "FULL_OPENCV" else 0.0
    if name == "FULL_OPENCV" and any(p[9:12]):
        return PixelCamera(cid, name, where, refused=(
            "its rational radial distortion (k4, k5, k6 not 0) is not a polynomial of the "
            "radius as postcal's k1..k3; calibrate with OPENCV or undistort the images in COLMAP"))
    return PixelCamera(cid, name, where, fx, fy, cx, cy, (k1, k2, k3), (p1, p2))


def quaternion_rotation(q: np.ndarray) -> np.ndarray:
    """The rotation of the Hamilton quaternion (w, x, y, z) of any non-zero magnitude (scaled
    first: no overflow or underflow of the squares, a quaternion of 1e160)."""
    scaled = q / np.abs(q).max()
    w, x, y, z = scaled / np.linalg.norm(scaled)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of the lines that are not comments."""
    if not path.is_file():
        raise InputError(f"{path}: no such file; a COLMAP text model is a folder with "
                         "cameras.txt, images.txt and points3D.txt (File > Export model as text)")
    text = read_text(path, "COLMAP's text export")
    return [(i + 1, line.rstrip("\r")) for i, line in enumerate(text.split("\n"))
            if not line.lstrip().startswith("#")]


def _floats(fields: list[str], path: Path, line: int, what: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in fields])
    except ValueError:
        raise InputError(f"{path}: line {line}: {what} must be numbers, found "
                         f"{' '.join(fields)[:80]!r}; the file must be COLMAP's text export"
                         ) from None
    return finite(values, f"{path}: line {line}", what)


def _int(text: str, path: Path, line: int, what: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise InputError(f"{path}: line {line}: {what} must be a whole number, not {text!r}; "
                         "the file must be COLMAP's text export") from None


def read_cameras(path: Path) -> dict[str, PixelCamera]:
    """Camera id -> camera (px)."""
    out: dict[str, PixelCamera] = {}
    for line, text in _lines(path):
        f = text.split()
        if not f:
            continue
        if len(f) < 4:
            raise InputError(f"{path}: line {line}: a camera line is CAMERA_ID MODEL WIDTH HEIGHT "
                             f"PARAMS, found {text[:80]!r}")
        cid, model = str(_int(f[0], path, line, "CAMERA_ID")), f[1]
        if model not in BY_NAME:
            raise InputError(f"{path}: line {line}: camera model {model} is not a COLMAP camera "
                             f"model; COLMAP has {', '.join(BY_NAME)}")
        if cid in out:
            raise InputError(f"{path}: line {line}: CAMERA_ID {cid} is also on "
                             f"{out[cid].where.rsplit(': ', 1)[-1]}; each camera is listed once")
        refused = MODELS[BY_NAME[model]][2]
        params = np.zeros(0) if refused else _floats(f[4:], path, line, f"the {model} parameters")
        out[cid] = pixel_camera(cid, model, params, f"{path}: line {line}")
    if not out:
        raise InputError(f"{path}: no camera; the file must be COLMAP's text export")
    return out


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


def read_colmap_text(folder: str | Path) -> Reconstruction:
    """Read a COLMAP text model: its cameras, the poses of its images and the observations of
    its points (see the module docstring)."""
    root = Path(folder)
    cams = read_cameras(root / "cameras.txt")
    known_points = read_points3d(root / "points3D.txt")
    path = root / "images.txt"
    lines = _lines(path)
    photo: list[str] = []
    camera_of: list[str] = []
    rotation: list[np.ndarray] = []
    centre: list[np.ndarray] = []
    obs_photo: list[np.ndarray] = []
    obs_point: list[np.ndarray] = []
    obs_uv: list[np.ndarray] = []
    obs_line: list[np.ndarray] = []
    image_ids: dict[int, int] = {}
    names: dict[str, int] = {}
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
        name = " ".join(f[9:])
        if not np.abs(pose[:4]).max() > 1e-6:
            raise InputError(f"{path}: line {line}: the quaternion QW QX QY QZ of image "
                             f"{name} is zero; the file must be COLMAP's text export "
                             "of a reconstructed model")
        cid = str(_int(f[8], path, line, "CAMERA_ID"))
        if cid not in cams:
            raise InputError(f"{path}: line {line}: camera {cid} is not in cameras.txt")
        pid = photo_id(name)
        if pid in names:
            raise InputError(f"{path}: line {line}: image {name} has the photo id {pid} of the "
                             f"image on line {names[pid]}; photo ids (names without extension) "
                             "must be unique")
        names[pid] = line
        R = quaternion_rotation(pose[:4])
        photo.append(pid)
        camera_of.append(cid)
        rotation.append(R)
        centre.append(centre_of(R, pose[4:], f"{path}: line {line}"))
        pline, ptext = lines[i + 1] if i + 1 < len(lines) else (line + 1, "")
        obs = ptext.split()
        if len(obs) % 3:
            raise InputError(f"{path}: line {pline}: the point line of image {name} must hold "
                             f"X Y POINT3D_ID triples; it has {len(obs)} fields")
        if obs:
            t = _floats(obs, path, pline, "X Y POINT3D_ID").reshape(-1, 3)
            keep = t[:, 2] >= 0
            whole = t[keep, 2]
            if not ((whole == np.floor(whole)) & (whole < 2.0 ** 63)).all():
                raise InputError(f"{path}: line {pline}: a POINT3D_ID of image {name} is not a "
                                 "whole number (or -1); the file must be COLMAP's text export")
            ids = whole.astype(np.int64)
            unknown = sorted(set(ids.tolist()) - known_points)
            if unknown:
                raise InputError(f"{path}: line {pline}: point {listing(unknown)} of image {name} "
                                 "is not in points3D.txt; export the whole model again (the "
                                 "files do not belong together)")
            obs_photo.append(np.full(ids.size, len(photo) - 1))
            obs_point.append(ids.astype(str).astype(object))
            obs_uv.append(t[keep, :2])
            obs_line.append(np.full(ids.size, pline))
        i += 2
    if not photo:
        raise InputError(f"{path}: no image; the file must be COLMAP's text export")
    if not obs_photo:
        raise InputError(f"{path}: no image point has a 3-D point (POINT3D_ID >= 0)")
    return Reconstruction(str(path), cams, tuple(photo), tuple(camera_of), np.array(rotation),
                          np.array(centre), str(path), np.concatenate(obs_photo),
                          np.concatenate(obs_point), np.vstack(obs_uv), np.concatenate(obs_line))
