"""Reconstructions of structure-from-motion programs as the inputs of ``postcal form``.

Every reader of a reconstruction gives a :class:`Reconstruction`: its cameras in the common
form of OpenCV's camera model in the file's own pixels (:class:`PixelCamera`), each photo's
pose (world to camera, camera axes x right, y down, z forward), the image observations of the
triangulated points in pixels (y down) and, where the file has them, capture times and GNSS
positions.  :func:`to_inputs` makes of it what form reads of a CSV: the
:class:`~postcal.formation.inputs.Measurements` in mm, the cameras
(:func:`postcal.formation.camera.opencv_camera`, one per photo where there are several) and
the flight (strips from the capture times and positions).  :func:`find_format` tells the
formats apart by their files.

The readers: :mod:`.colmap` (text) and :mod:`.colmap_binary`, :mod:`.opensfm`,
:mod:`.bundler`, :mod:`.openmvg`; docs/formats.md describes each.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.block import listing
from ..errors import InputError
from ..formation.camera import (
    InteriorOrientation,
    PhotoCameras,
    block_cameras,
    camera_from_mapping,
    camera_keys,
    camera_range,
    opencv_camera,
)
from ..formation.inputs import Flight, Measurements, check_measurements, strips_from_positions
from .inputcheck import not_a_file

log = logging.getLogger("postcal")

# format -> (name, the files it is read from); a folder holding all of one format's files is
# that format
FORMATS: dict[str, tuple[str, tuple[str, ...]]] = {
    "colmap-bin": ("COLMAP binary model", ("cameras.bin", "images.bin", "points3D.bin")),
    "colmap-text": ("COLMAP text model", ("cameras.txt", "images.txt", "points3D.txt")),
    "opensfm": ("OpenSfM reconstruction", ("reconstruction.json", "tracks.csv")),
    "bundler": ("Bundler v0.3 reconstruction", ("bundle.out", "list.txt")),
    "openmvg": ("OpenMVG scene", ("sfm_data.json",)),
}


@dataclass(frozen=True)
class PixelCamera:
    """A camera of a reconstruction in OpenCV's model (:func:`postcal.formation.camera.opencv_camera`),
    in the file's pixels: focal lengths fx, fy and principal point cx, cy (px), radial k1..k3
    and tangential p1, p2 on the normalised coordinates.  ``refused``: why the camera model
    cannot be expressed in postcal's (empty: it can)."""

    id: str
    model: str  # the format's own name of the camera model
    where: str  # file and line or record, for messages
    fx: float = 1.0
    fy: float = 1.0
    cx: float = 0.0
    cy: float = 0.0
    radial: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tangential: tuple[float, float] = (0.0, 0.0)
    refused: str = ""


@dataclass(frozen=True)
class Reconstruction:
    """What every reader gives: cameras, photos with their poses, and observations."""

    source: str  # the file of the photos, for messages
    cameras: Mapping[str, PixelCamera]
    photo: tuple[str, ...]  # photo ids (unique)
    camera_of: tuple[str, ...]  # the camera id of each photo
    rotation: np.ndarray  # (m, 3, 3) world to camera (x right, y down, z forward)
    centre: np.ndarray  # (m, 3) projection centres in the world frame
    obs_source: str  # the file of the observations
    obs_photo: np.ndarray  # (n,) index into photo
    obs_point: np.ndarray  # (n,) point ids (str)
    obs_uv: np.ndarray  # (n, 2) pixels, y down, in the frame of the camera's cx, cy
    obs_line: np.ndarray  # (n,) line or record of each observation, for messages
    record: str = "line"  # what obs_line counts
    times: Mapping[str, float] | None = None  # photo -> capture time, s
    gnss: Mapping[str, np.ndarray] | None = None  # photo -> GNSS position (3,), the world frame


def photo_id(name: str) -> str:
    """The photo id of an image name: its file name without the extension (``dir/S1F001.tif``
    is ``S1F001``)."""
    path = Path(name)
    return path.stem if path.suffix else path.name


def read_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise InputError(not_a_file(path))
    return path.read_bytes()


def read_text(path: Path, what: str) -> str:
    """A file as UTF-8 text (a byte-order mark allowed), NUL bytes refused."""
    data = read_bytes(path)
    if b"\x00" in data:
        line = data.count(b"\n", 0, data.index(b"\x00")) + 1
        raise InputError(f"{path}: line {line}: the file holds a NUL byte: a binary file, not "
                         f"{what}")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise InputError(f"{path}: line {line}: not UTF-8 text ({exc.reason}); the file must be "
                         f"{what}") from None


def load_json(path: Path, what: str) -> Any:
    """A JSON file; NaN and Infinity (not JSON, but Python's json reads them) refused."""
    text = read_text(path, what)

    def constant(name: str) -> Any:
        raise InputError(f"{path}: {name} is not a number; the file must be {what} with finite "
                         "numbers")

    try:
        return json.loads(text, parse_constant=constant)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: line {exc.lineno} column {exc.colno}: not JSON ({exc.msg}); "
                         f"the file must be {what}") from None
    except RecursionError:
        raise InputError(f"{path}: the JSON is nested too deeply to be {what}") from None


def finite(values: Any, where: str, what: str) -> np.ndarray:
    """``values`` as floats, every one finite, else an error naming ``where`` and ``what``."""
    try:
        out = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {what} must be numbers") from None
    if not np.isfinite(out).all():
        raise InputError(f"{where}: {what} must be finite numbers")
    return out


MAX_POSITION = 1e9  # m: a projection centre or GNSS position farther from the origin is no position


def centre_of(R: np.ndarray, t: np.ndarray, where: str) -> np.ndarray:
    """The projection centre C = -R^T t of a pose (world to camera), within
    :data:`MAX_POSITION` of the origin."""
    with np.errstate(all="ignore"):  # a translation of 1e308: checked below, not a warning
        C: np.ndarray = -R.T @ t
    return position(C, where, "the projection centre -R^T t")


def position(C: np.ndarray, where: str, what: str) -> np.ndarray:
    if not (np.isfinite(C).all() and np.abs(C).max() <= MAX_POSITION):
        raise InputError(f"{where}: {what} is {C.tolist()}: not a position within "
                         f"{MAX_POSITION:g} m of the origin")
    return C


def is_rotation(R: np.ndarray) -> bool:
    """R (3, 3) is a rotation matrix (orthonormal to 1e-6, determinant +1)."""
    if R.shape != (3, 3) or not np.abs(R).max() <= 1 + 1e-6:  # bounded first: R R^T cannot overflow
        return False
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0)


# --- the format of a path --------------------------------------------------------------------


def _bundler_files(path: Path) -> dict[str, Path]:
    """bundle.out and its image list: list.txt beside it, or the name with bundle -> list
    (OpenDroneMap's bundle_r000.out, list_r000.txt)."""
    named = path.with_name(path.name.replace("bundle", "list")).with_suffix(".txt")
    lst = next((p for p in (named, path.with_name("list.txt")) if p.is_file()), named)
    return {"bundle.out": path, "list.txt": lst}


def _a(fmt: str) -> str:
    name = FORMATS[fmt][0]
    return ("an " if name[0] in "AEIOU" else "a ") + name


def _files(folder: Path, fmt: str) -> dict[str, Path]:
    return {name: folder / name for name in FORMATS[fmt][1]}


def _missing(files: dict[str, Path]) -> list[str]:
    return [str(p) for p in files.values() if not p.is_file()]


def find_format(path: Path, fmt: str = "auto") -> tuple[str, dict[str, Path]]:
    """The format of MEASUREMENTS and its files: ``"csv"`` for a file that is not a
    reconstruction, else one of :data:`FORMATS` (``fmt`` ``"colmap"``: the binary or the text
    model of the folder).  A folder that holds only some files of a format, or none, or
    several formats, is an :class:`InputError` naming what is missing."""
    if fmt == "csv":
        return "csv", {}
    if path.is_file():
        if fmt == "auto":
            if path.suffix == ".json":  # OpenMVG's scene names its version first
                with open(path, "rb") as handle:
                    fmt = "openmvg" if b"sfm_data_version" in handle.read(4096) else "opensfm"
            elif path.suffix == ".out":
                fmt = "bundler"
            else:
                return "csv", {}
        if fmt == "bundler":
            files = _bundler_files(path)
        elif fmt == "opensfm":
            files = {"reconstruction.json": path, "tracks.csv": path.with_name("tracks.csv")}
        elif fmt == "openmvg":
            files = {"sfm_data.json": path}
        else:  # a file of a COLMAP model: its folder
            return find_format(path.parent, fmt)
        missing = _missing(files)
        if missing:
            raise InputError(f"{path}: {_a(fmt)} is read with "
                             f"{' and '.join(FORMATS[fmt][1])}; missing: {', '.join(missing)}")
        return fmt, files
    if not path.is_dir():
        raise InputError(not_a_file(path, "file or folder"))
    if fmt == "auto" and not any((path / n).is_file() for _, names in FORMATS.values()
                                 for n in names) and (path / "opensfm").is_dir():
        path = path / "opensfm"  # an OpenDroneMap project: its OpenSfM folder
    wanted = [f for f in FORMATS if fmt in ("auto", f) or (fmt == "colmap" and f.startswith("colmap"))]
    complete = [f for f in wanted if not _missing(_files(path, f))]
    if "colmap-bin" in complete and "colmap-text" in complete:
        # COLMAP itself prefers the binary files of a folder holding both (doc/format.rst)
        log.info("%s: a binary and a text COLMAP model: the binary one is read", path)
        complete.remove("colmap-text")
    if len(complete) == 1:
        return complete[0], _files(path, complete[0])
    if len(complete) > 1:
        raise InputError(f"{path}: the folder holds "
                         + " and ".join(_a(f) for f in complete)
                         + "; say which to read with --format " + " or ".join(complete))
    partial = [(f, _missing(_files(path, f))) for f in wanted
               if any(p.is_file() for p in _files(path, f).values())]
    if partial:
        f, missing = partial[0]
        raise InputError(f"{path}: {_a(f)} needs {', '.join(FORMATS[f][1])}; "
                         f"missing: {', '.join(Path(m).name for m in missing)} (export the "
                         "whole model into one folder)")
    kinds = "; ".join(f"{name}: {', '.join(files)}" for f, (name, files) in FORMATS.items()
                      if f in wanted)
    hint = ""
    if (path / "sfm_data.bin").is_file():
        hint = ("; OpenMVG's binary sfm_data.bin is not read: convert it with "
                "openMVG_main_ConvertSfM_DataFormat -i sfm_data.bin -o sfm_data.json")
    elif any(path.glob("*.out")):
        hint = f"; for a Bundler file of another name give the file ({next(path.glob('*.out')).name})"
    raise InputError(f"{path}: no reconstruction in the folder; postcal form reads a CSV file "
                     f"of measurements or a folder with the files of one of: {kinds}{hint}")


# --- the inputs of form --------------------------------------------------------------------


def _camera(pix: PixelCamera, keys: dict[str, Any], camera_source: str) -> InteriorOrientation:
    """The camera in mm: the pixel size of camera.yaml, then its other keys over the file's."""
    size = camera_from_mapping(keys, camera_source, require_focal=False).pixel_size
    if size is None:
        raise InputError(f"{pix.where}: a reconstruction is in pixels: give the pixel size in mm "
                         "in the camera file (--camera camera.yaml with 'pixel_size: 0.012'"
                         + (f", or 'cameras: {{{pix.id}: {{pixel_size: ...}}}}'" if pix.id else "")
                         + ")")
    if not (pix.fx > 0 and pix.fy > 0):
        raise InputError(f"{pix.where}: the focal length must be positive")
    lo, hi = camera_range("focal_length")
    for f in (pix.fy, pix.fx):  # fx is fy (1 + b1), |b1| <= 0.1: both in the range
        if not lo <= f * size <= hi:
            raise InputError(f"{pix.where}: the focal length {f:g} px times the pixel size "
                             f"{size:g} mm is {f * size:g} mm, outside {lo:g} to {hi:g} mm; "
                             "check pixel_size (mm) in the camera file")
    cam = opencv_camera(pix.fx, pix.fy, pix.radial, pix.tangential, size, pix.where)
    for name, values in (("decentering", cam.decentering), ("affinity", cam.affinity)):
        lo, hi = camera_range(name)
        if not all(lo <= v <= hi for v in values):
            what = ("p1, p2" if name == "decentering" else "fx / fy - 1")
            raise InputError(f"{pix.where}: the {name} of the camera ({what} of the "
                             f"{pix.model} model: {', '.join(f'{v:g}' for v in values)} in "
                             f"postcal's units) lies outside {lo:g} to {hi:g}; check the camera "
                             "parameters of the reconstruction")
    return camera_from_mapping(keys, camera_source, base=cam)


def to_inputs(rec: Reconstruction, camera: Any, camera_source: str, find_strips: bool = True
              ) -> tuple[Measurements, InteriorOrientation | PhotoCameras, Flight]:
    """The measurements (mm), the cameras and the flight of a reconstruction.

    ``camera`` (the mapping of camera.yaml) gives the pixel size (mm), required, and optionally
    the sd of an image coordinate (mm) and overrides of the cameras' keys (mm); ``cameras:``
    per camera id.  Image point: x = (u - cx) s, y = -(v - cy) s (y up).  Strips from the
    capture times where every photo has one, and the GNSS positions where every photo has one,
    else the projection centres (``find_strips=False``: given with ``--strips``).
    """
    if not len(rec.obs_photo):
        raise InputError(f"{rec.obs_source}: no image observation of a reconstructed point; the "
                         "files must be a reconstruction with its points")
    used = np.unique(rec.obs_photo)
    photos = [rec.photo[i] for i in used]
    of_photo = {rec.photo[i]: rec.camera_of[i] for i in used}
    ids = list(dict.fromkeys(of_photo.values()))
    for cid in ids:
        pix = rec.cameras[cid]
        if pix.refused:
            lone = [p for p, c in of_photo.items() if c == cid]
            raise InputError(f"{pix.where}: camera model {pix.model} of camera {cid} (photo "
                             f"{listing(lone)}) is not supported: {pix.refused}")
    keys = camera_keys(camera, camera_source, [str(c) for c in rec.cameras])
    cams = {cid: _camera(rec.cameras[cid], keys[cid], camera_source) for cid in ids}
    cam_of_obs = np.array([rec.camera_of[i] for i in range(len(rec.photo))], dtype=object)[rec.obs_photo]
    xy = np.empty((len(rec.obs_photo), 2))
    for cid in ids:
        rows = cam_of_obs == cid
        pix, s = rec.cameras[cid], cams[cid].pixel_size or 0.0
        xy[rows, 0] = (rec.obs_uv[rows, 0] - pix.cx) * s
        xy[rows, 1] = -(rec.obs_uv[rows, 1] - pix.cy) * s  # the photogrammetric y points up
    meas = Measurements(rec.obs_source, np.array(rec.photo, dtype=object)[rec.obs_photo],
                        np.asarray(rec.obs_point, dtype=object), xy,
                        np.full(len(xy), np.nan), np.asarray(rec.obs_line), rec.record)
    check_measurements(meas)
    centres = {rec.photo[i]: rec.centre[i] for i in used}
    up = -rec.rotation[used, 2, :].mean(axis=0)  # the mean viewing direction R^T e_z, reversed
    up /= np.linalg.norm(up)
    times = rec.times if rec.times and set(photos) <= set(rec.times) else None
    gnss = rec.gnss if rec.gnss and set(photos) <= set(rec.gnss) else None
    source = (("capture times and " if times else "") + ("GNSS positions" if gnss else "positions")
              + f" of {rec.source}")
    strips = (strips_from_positions({p: (gnss or centres)[p] for p in photos}, source,
                                    times=dict(times) if times else None)
              if find_strips else ())
    flight = Flight(source, strips, centres, (float(up[0]), float(up[1]), float(up[2])),
                    inferred=times is None)
    return meas, block_cameras(cams, of_photo), flight
