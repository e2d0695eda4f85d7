"""Reader of an OpenMVG scene (``sfm_data.json``: views, intrinsics, extrinsics and structure
with its observations) for ``postcal form``.

The layout is OpenMVG's cereal serialisation (src/openMVG/sfm/sfm_data_io_cereal.cpp,
sfm_view_io.hpp, sfm_view_priors_io.hpp, sfm_landmark_io.hpp, geometry/pose3_io.hpp,
cameras/Camera_*_io.hpp) in cereal's JSON archive (include/cereal/types/polymorphic.hpp,
memory.hpp of USCiLab/cereal):

- ``sfm_data_version`` ("0.3" since OpenMVG 1.1), ``views``, ``intrinsics``, ``extrinsics``,
  ``structure``.  A map is a list of ``{"key": id, "value": ...}``.
- A view or an intrinsic is a polymorphic pointer: ``polymorphic_id`` (0x40000000: the base
  type; with the bit 0x80000000 set a new type whose ``polymorphic_name`` follows, its number
  the other bits; else the number of a type named before) and ``ptr_wrapper`` ``{"id", "data"}``
  (``data`` only where the id has the bit 0x80000000; else the id of a pointer given before).
  The numbers count through the whole file.
- A view's data: ``filename``, ``id_view``, ``id_intrinsic``, ``id_pose``, ``width``,
  ``height``; a ``view_priors`` view also ``use_pose_center_prior`` and ``center`` (the GNSS
  position, the scene's frame).
- An intrinsic's data: ``width``, ``height``, ``focal_length``, ``principal_point`` (px) and,
  by type, ``disto_k1`` [k1] (``pinhole_radial_k1``), ``disto_k3`` [k1, k2, k3]
  (``pinhole_radial_k3``), ``disto_t2`` [k1, k2, k3, t1, t2] (``pinhole_brown_t2``, t1 and t2
  OpenCV's p1 and p2: Camera_Pinhole_Brown.hpp), none (``pinhole``); the distortion acts on
  the normalised coordinates (X/Z, Y/Z), the pixel is focal (x_d, y_d) + principal_point, y
  down: OpenCV's model with fx = fy.  ``fisheye`` and ``spherical`` are refused with the
  reason.
- An extrinsic (pose): ``rotation`` (3 x 3, rows, world to camera; x right, y down, z forward)
  and ``center``: x_cam = R (X - C).
- A landmark: ``X`` and ``observations``, a map of view id to ``{"id_feat", "x": [u, v]}``
  (px).  Point id in block.csv: the landmark's key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .sfm import PixelCamera, Reconstruction, finite, is_rotation, load_json, photo_id, position

MSB, MSB2 = 0x80000000, 0x40000000  # cereal's flags of a new id and of the base type
WHAT = "OpenMVG's sfm_data.json"
FISHEYE = ("a fisheye model: its image radius grows with the angle of the ray, where "
           "postcal's camera is central perspective; export undistorted images "
           "(openMVG_main_ExportUndistortedImages) and reconstruct them with a pinhole model")
DISTORTION = {"pinhole": ("", 0), "pinhole_radial_k1": ("disto_k1", 1),
              "pinhole_radial_k3": ("disto_k3", 3), "pinhole_brown_t2": ("disto_t2", 5)}


def _list(doc: dict[str, Any], key: str, path: Path) -> list[Any]:
    value = doc.get(key)
    if not isinstance(value, list) or not all(isinstance(v, dict) and "key" in v and "value" in v
                                              for v in value):
        raise InputError(f"{path}: {key} must be a list of {{key, value}} entries; the file must "
                         f"be {WHAT}")
    return value


def _index(value: Any, where: str, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2 ** 32:
        raise InputError(f"{where}: {what} must be a whole number from 0 to 4294967295, not "
                         f"{value!r:.40}")
    return value


class _Pointers:
    """cereal's registries of polymorphic type names and of shared pointers, in file order."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.names: dict[int, str] = {}
        self.data: dict[int, dict[str, Any]] = {}

    def read(self, value: Any, where: str) -> tuple[str, dict[str, Any]]:
        """(type name, "" for the base type; the pointee's data) of a polymorphic pointer."""
        if not isinstance(value, dict):
            raise InputError(f"{where}: not a polymorphic pointer (an object); the file must be {WHAT}")
        pid = _index(value.get("polymorphic_id"), where, "polymorphic_id")
        if pid == 0:
            raise InputError(f"{where}: a null pointer; the file must be {WHAT}")
        if pid == MSB2:
            name = ""
        elif pid & MSB:
            given = value.get("polymorphic_name")
            if not isinstance(given, str):
                raise InputError(f"{where}: polymorphic_name is missing")
            name = self.names[pid & ~MSB] = given
        elif pid in self.names:
            name = self.names[pid]
        else:
            raise InputError(f"{where}: polymorphic_id {pid} names no type given before")
        wrapper = value.get("ptr_wrapper")
        if not isinstance(wrapper, dict):
            raise InputError(f"{where}: ptr_wrapper is missing")
        wid = _index(wrapper.get("id"), where, "ptr_wrapper id")
        if wid & MSB:
            data = wrapper.get("data")
            if not isinstance(data, dict):
                raise InputError(f"{where}: ptr_wrapper data is missing")
            self.data[wid & ~MSB] = data
        elif wid in self.data:
            data = self.data[wid]
        else:
            raise InputError(f"{where}: ptr_wrapper id {wid} names no pointer given before")
        return name, data


def _numbers(obj: dict[str, Any], key: str, where: str, n: int) -> np.ndarray:
    values = finite(obj.get(key), where, f"{key} ({n} numbers)")
    if values.shape != (n,):
        raise InputError(f"{where}: {key} must be {n} numbers")
    return values


def _intrinsic(cid: str, kind: str, data: dict[str, Any], where: str) -> PixelCamera:
    if kind in ("fisheye", "spherical"):
        return PixelCamera(cid, kind, where, refused=FISHEYE if kind == "fisheye" else
                           "a spherical panorama, not a central-perspective photo")
    if kind not in DISTORTION:
        raise InputError(f"{where}: intrinsic type {kind or 'IntrinsicBase'!r} is not one of "
                         f"OpenMVG's ({', '.join(DISTORTION)}, fisheye, spherical)")
    f = finite(data.get("focal_length"), where, "focal_length")
    if f.shape != ():
        raise InputError(f"{where}: focal_length must be a number")
    cx, cy = _numbers(data, "principal_point", where, 2)
    key, n = DISTORTION[kind]
    d = list(_numbers(data, key, where, n)) if n else []
    k = (d[:3] + [0.0, 0.0, 0.0])[:3]
    p = (d[3], d[4]) if n == 5 else (0.0, 0.0)
    return PixelCamera(cid, kind, where, float(f), float(f), float(cx), float(cy),
                       (float(k[0]), float(k[1]), float(k[2])), (float(p[0]), float(p[1])))


def read_openmvg(scene: str | Path) -> Reconstruction:
    """Read an OpenMVG sfm_data.json (see the module docstring)."""
    path = Path(scene)
    doc = load_json(path, WHAT)
    if not isinstance(doc, dict) or not isinstance(doc.get("sfm_data_version"), str):
        raise InputError(f"{path}: no sfm_data_version; the file must be {WHAT}")
    version = doc["sfm_data_version"]
    if version < "0.3":
        raise InputError(f"{path}: sfm_data_version {version} (OpenMVG before 1.1) has views "
                         "without types; save the scene again with a current OpenMVG "
                         "(openMVG_main_ConvertSfM_DataFormat)")
    ptr = _Pointers(path)
    views: dict[int, dict[str, Any]] = {}
    priors: dict[int, np.ndarray] = {}
    for i, entry in enumerate(_list(doc, "views", path)):
        where = f"{path}: views[{i}] (view {entry['key']})"
        kind, data = ptr.read(entry["value"], where)
        vid = _index(data.get("id_view"), where, "id_view")
        if vid in views:
            raise InputError(f"{where}: id_view {vid} is also that of another view")
        if not isinstance(data.get("filename"), str):
            raise InputError(f"{where}: filename is missing")
        views[vid] = data | {"where": where}
        if kind == "view_priors" and data.get("use_pose_center_prior") is True:
            priors[vid] = _numbers(data, "center", where, 3)
    cams: dict[str, PixelCamera] = {}
    for i, entry in enumerate(_list(doc, "intrinsics", path)):
        cid = str(_index(entry["key"], f"{path}: intrinsics[{i}]", "key"))
        where = f"{path}: intrinsics[{i}] (intrinsic {cid})"
        kind, data = ptr.read(entry["value"], where)
        cams[cid] = _intrinsic(cid, kind, data, where)
    poses: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for i, entry in enumerate(_list(doc, "extrinsics", path)):
        where = f"{path}: extrinsics[{i}] (pose {entry['key']})"
        value = entry["value"]
        if not isinstance(value, dict):
            raise InputError(f"{where}: a pose must be an object with rotation and center")
        R = finite(value.get("rotation"), where, "rotation (3 x 3 numbers)")
        if not is_rotation(R):
            raise InputError(f"{where}: rotation must be a rotation matrix, 3 rows of 3 numbers")
        poses[_index(entry["key"], where, "key")] = (R, _numbers(value, "center", where, 3))
    index: dict[int, int] = {}
    photo: list[str] = []
    camera_of: list[str] = []
    rotation: list[np.ndarray] = []
    centre: list[np.ndarray] = []
    seen: dict[str, int] = {}
    for vid, data in views.items():
        pose = data.get("id_pose")
        if pose not in poses:
            continue  # not reconstructed
        cid = str(data.get("id_intrinsic"))
        if cid not in cams:
            raise InputError(f"{data['where']}: id_intrinsic {cid} is not in intrinsics")
        pid = photo_id(data["filename"])
        if pid in seen:
            raise InputError(f"{data['where']}: the photo id {pid} (the file name without "
                             f"extension) is also that of view {seen[pid]}; photo ids must be "
                             "unique")
        seen[pid] = vid
        index[vid] = len(photo)
        photo.append(pid)
        camera_of.append(cid)
        rotation.append(poses[pose][0])
        centre.append(position(poses[pose][1], data["where"], "the pose's center"))
    obs_photo, obs_point, obs_uv, obs_line = [], [], [], []
    for i, entry in enumerate(_list(doc, "structure", path)):
        key = _index(entry["key"], f"{path}: structure[{i}]", "key")
        where = f"{path}: structure[{i}] (landmark {key})"
        value = entry["value"]
        obs = value.get("observations") if isinstance(value, dict) else None
        if not isinstance(obs, list):
            raise InputError(f"{where}: observations (a list) is missing")
        for o in obs:
            if not (isinstance(o, dict) and isinstance(o.get("value"), dict)):
                raise InputError(f"{where}: an observation must be {{key, value}}")
            vid = _index(o.get("key"), where, "the view of an observation")
            if vid not in index:
                state = "has no pose" if vid in views else "is not in views"
                raise InputError(f"{where}: observed in view {vid}, which {state}; the "
                                 f"file must be {WHAT}")
            obs_photo.append(index[vid])
            obs_uv.append(o["value"].get("x"))
            obs_point.append(str(key))
            obs_line.append(key)
    try:  # all at once; a bad one is then found and named
        uv = np.array(obs_uv, dtype=float).reshape(-1, 2)
        ok = len(uv) == len(obs_uv) and bool(np.isfinite(uv).all())
    except (TypeError, ValueError):
        ok = False
    if not ok:
        for x, key in zip(obs_uv, obs_line):
            _numbers({"x": x}, "x", f"{path}: landmark {key}", 2)
    gnss = {photo[index[v]]: c for v, c in priors.items() if v in index}
    return Reconstruction(str(path), cams, tuple(photo), tuple(camera_of),
                          np.array(rotation).reshape(-1, 3, 3), np.array(centre).reshape(-1, 3),
                          str(path), np.array(obs_photo, dtype=int),
                          np.array(obs_point, dtype=object), uv,
                          np.array(obs_line, dtype=np.int64), record="landmark", gnss=gnss)
