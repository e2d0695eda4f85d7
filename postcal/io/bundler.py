"""Reader of a Bundler v0.3 reconstruction (``bundle.out`` + ``list.txt``), as Bundler,
VisualSFM, older OpenDroneMap (``bundle_r000.out``, ``list_r000.txt``) and Metashape's export
write it, for ``postcal form``.

The layout is Bundler's manual ("Output format", README.md of snavely/bundler_sfm; its reader
BaseApp::ReadBundleFile, src/BundleIO.cpp):

- ``bundle.out``: the line ``# Bundle file v0.3``, then ``<num_cameras> <num_points>``; per
  camera five lines: ``f k1 k2``, the rotation R (three lines of three numbers) and the
  translation t; per point three lines: its position, its colour and its view list
  ``n (camera key x y) * n``.  The cameras are in the order of the image list.
- ``list.txt``: one image per line (``name [0 focal]``), as many as cameras.

Projection (the manual): ``P = R X + t``, ``p = -P / P.z``, ``p' = f r(p) p`` with
``r(p) = 1 + k1 |p|^2 + k2 |p|^4``; image coordinates in pixels from the image centre, x right,
y up; the camera looks down its -z axis, so its frame is the photogrammetric one (x right,
y up, z back).  In the common form of the readers (x right, y down, z forward) the pose is
D R with D = diag(1, -1, -1), the observation (x, -y) and the camera OpenCV's with fx = fy = f,
cx = cy = 0 and k1, k2.  A camera with f <= 100 px is not reconstructed (Bundler writes a
camera it did not add as lines of zeros, and its reader takes f <= 100 as no information, both
in src/BundleIO.cpp) and its views are left out.
Every camera is its own; cameras of the same f, k1, k2 are one camera, named by its first
photo.  Point id in block.csv: the point's index in the file (0-based, as the view list
counts cameras).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..core.block import listing
from ..errors import InputError
from .sfm import PixelCamera, Reconstruction, centre_of, is_rotation, photo_id, read_text

log = logging.getLogger("postcal")

HEADER = "# Bundle file v0.3"
MIN_FOCAL = 100.0  # px: Bundler's own reader takes a camera of f <= 100 as not reconstructed
D = np.diag([1.0, -1.0, -1.0])  # Bundler's camera axes (y up, z back) -> x right, y down, z forward


def _numbers(text: str, path: Path, line: int, count: int | None, what: str) -> np.ndarray:
    try:
        values = np.array(text.split(), dtype=float)
    except ValueError:
        raise InputError(f"{path}: line {line}: {what} must be numbers, found {text[:80]!r}; the "
                         "file must be Bundler's bundle.out") from None
    if count is not None and values.size != count:
        raise InputError(f"{path}: line {line}: {what} must be {count} numbers, found "
                         f"{values.size}: a Bundler v0.3 file has three numbers a line there")
    if not np.isfinite(values).all():
        raise InputError(f"{path}: line {line}: {what} must be finite numbers")
    return values


def read_list(path: Path, n: int) -> list[str]:
    """The photo ids of the image list, one per camera."""
    lines = [(i + 1, line.split()[0]) for i, line in
             enumerate(read_text(path, "Bundler's image list").split("\n")) if line.strip()]
    if len(lines) != n:
        raise InputError(f"{path}: {len(lines)} images, but the bundle file has {n} cameras; "
                         "the image list must be the one the bundle file was made with")
    ids: dict[str, int] = {}
    for line, name in lines:
        pid = photo_id(name)
        if pid in ids:
            raise InputError(f"{path}: line {line}: image {name} has the photo id {pid} of line "
                             f"{ids[pid]}; photo ids (names without extension) must be unique")
        ids[pid] = line
    return list(ids)


def read_bundler(bundle: str | Path, image_list: str | Path) -> Reconstruction:
    """Read a Bundler v0.3 reconstruction (see the module docstring)."""
    path = Path(bundle)
    lines = read_text(path, "Bundler's bundle.out").split("\n")
    if lines[0].strip() != HEADER:
        raise InputError(f"{path}: line 1: {lines[0][:60]!r}, not {HEADER!r}: postcal reads "
                         "Bundler v0.3 files")
    counts = lines[1].split() if len(lines) > 1 else []
    if len(counts) != 2 or not all(c.isdigit() and len(c) <= 18 for c in counts):
        raise InputError(f"{path}: line 2: the numbers of cameras and points, two whole "
                         f"numbers, not {lines[1][:60] if len(lines) > 1 else ''!r}")
    n_cam, n_pt = int(counts[0]), int(counts[1])
    need = 2 + 5 * n_cam + 3 * n_pt
    if need > len(lines) - (lines[-1] == ""):  # the counts against the lines the file has
        raise InputError(f"{path}: line 2: {n_cam} cameras and {n_pt} points need {need} lines, "
                         f"the file has {len(lines)}: it is cut short or the counts are wrong")
    photos = read_list(Path(image_list), n_cam)
    cams: dict[str, PixelCamera] = {}
    by_params: dict[tuple[float, ...], str] = {}
    camera_of, rotation, centre, registered = [], [], [], []
    for i in range(n_cam):
        at = 3 + 5 * i  # the file line of the camera's first line
        fk = _numbers(lines[at - 1], path, at, 3, f"f k1 k2 of camera {i}")
        R = np.vstack([_numbers(lines[at + j], path, at + j + 1, 3, f"row {j + 1} of R of camera {i}")
                       for j in range(3)])
        t = _numbers(lines[at + 3], path, at + 4, 3, f"t of camera {i}")
        registered.append(fk[0] > MIN_FOCAL)
        if registered[-1] and not is_rotation(R):
            raise InputError(f"{path}: line {at + 1}: R of camera {i} is not a rotation matrix; "
                             "the file must be Bundler's bundle.out")
        key = tuple(fk.tolist())
        if key not in by_params:
            by_params[key] = photos[i]
            cams[photos[i]] = PixelCamera(photos[i], "Bundler (f, k1, k2)", f"{path}: line {at}",
                                          fk[0], fk[0], 0.0, 0.0, (fk[1], fk[2], 0.0))
        camera_of.append(by_params[key])
        rotation.append(D @ R)
        centre.append(centre_of(R, t, f"{path}: line {at + 4}") if registered[-1] else np.zeros(3))
    obs_photo, obs_point, obs_uv, obs_line = [], [], [], []
    first = 2 + 5 * n_cam  # 0-based index of the first point line
    for k in range(n_pt):
        line = first + 3 * k + 3  # the file line of the view list
        views = _numbers(lines[line - 1], path, line, None, f"the view list of point {k}")
        m = int(views[0]) if views.size else -1
        if views.size == 0 or views[0] != m or m < 0 or views.size != 1 + 4 * m:
            raise InputError(f"{path}: line {line}: the view list of point {k} must be its "
                             f"length n and n quadruplets camera key x y; it has {views.size} "
                             "numbers")
        quad = views[1:].reshape(m, 4)
        cam = quad[:, 0]
        if ((cam < 0) | (cam >= n_cam) | (cam != np.round(cam))).any():
            bad = cam[(cam < 0) | (cam >= n_cam) | (cam != np.round(cam))][0]
            raise InputError(f"{path}: line {line}: point {k} is seen in camera {bad:g}, but "
                             f"the cameras are 0 to {n_cam - 1}")
        cam_i = cam.astype(int)
        seen = np.array([registered[c] for c in cam_i], dtype=bool)
        obs_photo.append(cam_i[seen])
        obs_point.append(np.full(seen.sum(), str(k), dtype=object))
        obs_uv.append(np.column_stack([quad[seen, 2], -quad[seen, 3]]))  # y up -> y down
        obs_line.append(np.full(seen.sum(), line))
    unregistered = [photos[i] for i in range(n_cam) if not registered[i]]
    if unregistered and len(unregistered) < n_cam:
        log.info("%s: camera %s not reconstructed (f <= %g px)", path,
                                          listing(unregistered), MIN_FOCAL)
    if not any(registered):
        raise InputError(f"{path}: no camera is reconstructed (every f is {MIN_FOCAL:g} px or "
                         "less); the file must be a Bundler reconstruction")
    empty = np.zeros(0)
    return Reconstruction(
        str(path), cams, tuple(photos), tuple(camera_of), np.array(rotation), np.array(centre),
        str(path), np.concatenate(obs_photo) if obs_photo else empty.astype(int),
        np.concatenate(obs_point) if obs_point else empty.astype(object),
        np.vstack(obs_uv) if obs_uv else np.zeros((0, 2)),
        np.concatenate(obs_line) if obs_line else empty.astype(int))
