"""Reader of a COLMAP binary model (``cameras.bin``, ``images.bin``, ``points3D.bin``), COLMAP's
default output, for ``postcal form``.

The layout is COLMAP's writer and reader (src/colmap/scene/reconstruction_io_binary.cc; all
little endian, doc/format.rst "Binary File Format"), with the types of src/colmap/util/types.h
(camera_t, image_t, point2D_t uint32, point3D_t uint64):

- cameras.bin: uint64 number of cameras; per camera uint32 camera_id, int32 model_id, uint64
  width, uint64 height, then the model's parameters as float64 (their number is the model's,
  :data:`postcal.io.colmap.MODELS`: the file does not store it).
- images.bin: uint64 number of registered images; per image uint32 image_id, float64 qw, qx,
  qy, qz, tx, ty, tz (world to camera), uint32 camera_id, the name as bytes ending with NUL,
  uint64 number of 2-D points, then per point float64 x, y and uint64 point3D_id
  (2^64 - 1: no 3-D point).
- points3D.bin: uint64 number of points; per point uint64 point3D_id, float64 x, y, z, uint8
  r, g, b, float64 error, uint64 track length, then per track element uint32 image_id and
  uint32 point2D_idx.

The meaning of every field is that of the text model (:mod:`.colmap`).  Every count is checked
against the bytes left in the file before anything is read or allocated, so a damaged count
cannot claim more memory than the file has; a record cut short, an unknown camera model, ids
that do not resolve and bytes after the last record are errors naming the file and the record
(1-based).  rigs.bin and frames.bin (COLMAP 3.12 on) are not needed: images.bin holds every
registered image's pose.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..core.block import listing
from ..errors import InputError
from .colmap import INVALID_POINT, MODELS, pixel_camera, quaternion_rotation
from .sfm import PixelCamera, Reconstruction, centre_of, finite, photo_id, read_bytes

POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<u8")])  # one 2-D point of images.bin


class _Bytes:
    """A binary file read field by field, every read checked against its end."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data = read_bytes(path)
        self.pos = 0

    def left(self) -> int:
        return len(self.data) - self.pos

    def fail(self, what: str) -> InputError:
        return InputError(f"{self.path}: {what}; the file must be COLMAP's binary model as "
                          "COLMAP writes it (export the model again)")

    def take(self, fmt: str, where: str) -> tuple[int | float, ...]:
        size = struct.calcsize(fmt)
        if self.left() < size:
            raise self.fail(f"{where}: the file ends inside the record ({self.left()} bytes left, "
                            f"{size} needed): it is cut short")
        values = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return values

    def count(self, per: int, what: str) -> int:
        """A uint64 count of records of at least ``per`` bytes each, checked against the file."""
        (n,) = self.take("<Q", f"the number of {what}")
        if int(n) * per > self.left():
            raise self.fail(f"the number of {what} is {n}, but {self.left()} bytes are left: "
                            f"at most {self.left() // per} records of {per} bytes or more")
        return int(n)

    def end(self) -> None:
        if self.left():
            raise self.fail(f"{self.left()} bytes after the last record (a wrong or damaged file)")


def read_cameras_binary(path: Path) -> dict[str, PixelCamera]:
    f = _Bytes(path)
    out: dict[str, PixelCamera] = {}
    for i in range(f.count(24, "cameras")):
        where = f"record {i + 1}"
        cid, model, _, _ = f.take("<IiQQ", where)
        if model not in MODELS:
            raise f.fail(f"{where}: camera model id {model} is not one of COLMAP's "
                         f"(0 to {max(MODELS)})")
        name, n, _ = MODELS[int(model)]
        params = np.array(f.take(f"<{n}d", f"{where} ({name}, {n} parameters)"))
        if str(cid) in out:
            raise f.fail(f"{where}: camera_id {cid} is also in {out[str(cid)].where}")
        at = f"{path}: {where} (camera {cid})"
        out[str(cid)] = pixel_camera(str(cid), name, finite(params, at, f"the {name} parameters")
                                     if not MODELS[int(model)][2] else params, at)
    f.end()
    if not out:
        raise f.fail("no camera")
    return out


def read_points3d_binary(path: Path) -> np.ndarray:
    """The point3D ids (uint64), each once."""
    f = _Bytes(path)
    n = f.count(51, "points")
    ids = np.empty(n, dtype=np.uint64)
    for i in range(n):
        where = f"record {i + 1}"
        ids[i], track = f.take("<Q24x3x8xQ", where)
        if int(track) * 8 > f.left():
            raise f.fail(f"{where}: a track of {track} elements, but {f.left()} bytes are left: "
                         "the file is cut short or the length is wrong")
        f.pos += int(track) * 8
    f.end()
    unique, first, counts = np.unique(ids, return_index=True, return_counts=True)
    if (counts > 1).any():
        dup = unique[counts > 1][0]
        rec = np.flatnonzero(ids == dup)[:2] + 1
        raise f.fail(f"records {rec[0]} and {rec[1]}: point3D_id {dup} is listed twice")
    return unique


def read_colmap_binary(folder: str | Path) -> Reconstruction:
    """Read a COLMAP binary model: its cameras, the poses of its images and the observations of
    its points (see the module docstring)."""
    root = Path(folder)
    cams = read_cameras_binary(root / "cameras.bin")
    known = read_points3d_binary(root / "points3D.bin")
    f = _Bytes(root / "images.bin")
    photo: list[str] = []
    camera_of: list[str] = []
    rotation: list[np.ndarray] = []
    centre: list[np.ndarray] = []
    obs_photo: list[np.ndarray] = []
    obs_point: list[np.ndarray] = []
    obs_uv: list[np.ndarray] = []
    obs_record: list[np.ndarray] = []
    obs_id: list[np.ndarray] = []
    names_of: dict[int, str] = {}
    image_ids: dict[int, int] = {}
    names: dict[str, int] = {}
    for i in range(f.count(73, "images")):
        where = f"record {i + 1}"
        record = f.take("<I7dI", where)
        image_id, pose_t, cid = int(record[0]), record[1:8], int(record[8])
        end = f.data.find(b"\x00", f.pos)
        if end < 0:
            raise f.fail(f"{where}: the image name has no terminating NUL byte: the file is cut "
                         "short")
        try:
            name = f.data[f.pos:end].decode("utf-8")
        except UnicodeDecodeError:
            raise f.fail(f"{where}: the image name is not UTF-8 text") from None
        f.pos = end + 1
        where = f"record {i + 1} (image {name})"
        pose = finite(pose_t, f"{f.path}: {where}", "the pose qw qx qy qz tx ty tz")
        if image_id in image_ids:
            raise f.fail(f"{where}: image_id {image_id} is also in record {image_ids[image_id]}")
        image_ids[image_id] = i + 1
        if not np.abs(pose[:4]).max() > 1e-6:
            raise f.fail(f"{where}: the quaternion qw qx qy qz is zero")
        if str(cid) not in cams:
            raise f.fail(f"{where}: camera {cid} is not in cameras.bin (the files do not belong "
                         "together)")
        pid = photo_id(name)
        if pid in names:
            raise f.fail(f"{where}: the photo id {pid} (the name without extension) is also "
                         f"that of record {names[pid]}; photo ids must be unique")
        names[pid] = i + 1
        n = f.count(POINT2D.itemsize, f"2-D points of {where}")
        points = np.frombuffer(f.data, POINT2D, n, f.pos)
        f.pos += n * POINT2D.itemsize
        points = points[points["id"] != INVALID_POINT]
        uv = np.column_stack([points["x"], points["y"]])
        finite(uv, f"{f.path}: {where}", "the image coordinates x, y")
        R = quaternion_rotation(pose[:4])
        photo.append(pid)
        camera_of.append(str(cid))
        rotation.append(R)
        centre.append(centre_of(R, pose[4:], f"{f.path}: {where}"))
        obs_photo.append(np.full(len(uv), len(photo) - 1))
        obs_point.append(points["id"].astype(str).astype(object))
        obs_id.append(points["id"])
        names_of[i + 1] = name
        obs_uv.append(uv)
        obs_record.append(np.full(len(uv), i + 1))
    f.end()
    if not photo:
        raise f.fail("no image")
    ids = np.concatenate(obs_id)
    unknown = ~np.isin(ids, known)  # once for the whole file (known is sorted and unique)
    if unknown.any():
        rec = np.concatenate(obs_record)[unknown][0]
        raise f.fail(f"record {rec} (image {names_of[rec]}): point "
                     f"{listing(np.unique(ids[unknown]))} is not in points3D.bin (the files do "
                     "not belong together)")
    return Reconstruction(str(f.path), cams, tuple(photo), tuple(camera_of), np.array(rotation),
                          np.array(centre), str(f.path), np.concatenate(obs_photo),
                          np.concatenate(obs_point), np.vstack(obs_uv),
                          np.concatenate(obs_record), record="record")
