"""The interior orientation of the cameras for model formation (``postcal form``): the
camera.yaml keys, checked as settings, the reduction of image coordinates to the principal
point free of distortion (docs/form.md, the camera file; step 1 of
:mod:`postcal.formation.form`), several cameras in one block, and the mapping of the OpenCV
camera model (COLMAP, OpenSfM, OpenMVG, Bundler) onto postcal's.

Not :class:`postcal.config.Camera`, which differs in meaning: that is the ``camera`` section of
postcal.yaml, what the adjustment needs of the camera (the camera constant, optional there as
``--focal-length`` may give it, and the sd of an image coordinate in its stochastic model, null
estimated and 0 not modelled, up to 0.1 mm).  :class:`InteriorOrientation` is what the image
reduction needs (the camera constant required, the principal point, the distortion, a
default sd of the measurements up to 1 mm, the pixel size of SfM input) and names the file of
its distortion in messages.  One type for both would let each file accept the other's keys
(and write them into the results); the camera constant's range is the one
:data:`postcal.config.FOCAL_LENGTH`.  Reading camera.yaml is
:func:`postcal.io.measurements.read_camera`.

The lens and sensor model (a forward model: what the camera does to the ideal image point
(x, y) in mm, reduced to the principal point, photogrammetric axes: x right, y up)::

    r^2 = x^2 + y^2,  c = 1 + k1 r^2 + k2 r^4 + k3 r^6
    x_d = x c + p1 (r^2 + 2 x^2) + 2 p2 x y                  (radial + decentering,
    y_d = y c + p2 (r^2 + 2 y^2) + 2 p1 x y                   Brown 1966 / Fraser 1997 order)
    x_m = x0 + x_d + b1 x_d + b2 y_d,   y_m = y0 + y_d        (affinity b1, non-orthogonality b2)

k1, k2, k3 in mm^-2, mm^-4, mm^-6, p1, p2 in mm^-1, b1, b2 without unit.  This is the
photogrammetric parameter set of Brown (1966) and Fraser (1997, "Digital camera
self-calibration", ISPRS J. 52: 149-159) written as a forward model like OpenCV's and
Metashape's (the distortion added to the ideal point, not a correction of the measured one);
p1 goes with x as in Brown and Metashape, where OpenCV's p1 goes with y.
:func:`opencv_camera` maps the OpenCV form onto it.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..config import FOCAL_LENGTH, MEASUREMENT_SD
from ..core.parameters import FloatArray
from ..errors import InputError
from ..settings import key, overlay, rule_of


@dataclass(frozen=True)
class InteriorOrientation:
    """Interior orientation of one camera (the model of the module docstring).

    Radial distortion ``dr = k1 r^3 + k2 r^5 + k3 r^7`` (mm, r in mm), the decentering and the
    affinity are added to the true image point by the lens and the sensor; :meth:`correct`
    removes them.
    """

    source: str  # file name for messages (the file of the distortion)
    focal_length: float = key(dataclasses.MISSING, **FOCAL_LENGTH)  # camera constant f, mm
    principal_point: tuple[float, float] = (0.0, 0.0)  # x0, y0 in the fiducial frame, mm
    # k1 (mm^-2), k2 (mm^-4), k3 (mm^-6); fewer: the others 0
    radial: tuple[float, float, float] = key((0.0, 0.0, 0.0), pad=True)
    # sd of an image coordinate where the measurements give none, mm
    sd: float | None = key(None, **MEASUREMENT_SD)
    pixel_size: float | None = key(None, lo=1e-5, hi=1.0, unit="mm")  # mm per pixel (SfM input only)
    # decentering p1, p2 (mm^-1): x_d += p1 (r^2 + 2 x^2) + 2 p2 x y, y_d += p2 (r^2 + 2 y^2) + 2 p1 x y
    decentering: tuple[float, float] = key((0.0, 0.0), pad=True, lo=-0.05, hi=0.05, unit="mm^-1")
    # affinity b1 and non-orthogonality b2 (no unit): x_m = x_d + b1 x_d + b2 y_d
    affinity: tuple[float, float] = key((0.0, 0.0), pad=True, lo=-0.1, hi=0.1)

    def _terms(self, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The radial factor c (n, 1) and the decentering shift (n, 2) of ideal points u, mm."""
        k1, k2, k3 = self.radial
        p1, p2 = self.decentering
        x, y = u[:, 0], u[:, 1]
        r2 = x * x + y * y
        c: FloatArray = (1 + r2 * (k1 + r2 * (k2 + r2 * k3)))[:, None]
        t: FloatArray = np.column_stack([p1 * (r2 + 2 * x * x) + 2 * p2 * x * y,
                                         p2 * (r2 + 2 * y * y) + 2 * p1 * x * y])
        return c, t

    def correct(self, xy: np.ndarray) -> np.ndarray:
        """Image coordinates (n, 2) in mm reduced to the principal point, affinity and
        distortion removed (the inverse of the model of the module docstring)."""
        d: FloatArray = np.asarray(xy, dtype=float) - np.asarray(self.principal_point)
        b1, b2 = self.affinity
        if b1 or b2:  # linear: exact
            d = np.column_stack([(d[:, 0] - b2 * d[:, 1]) / (1 + b1), d[:, 1]])
        if not (any(self.radial) or any(self.decentering)):
            return d
        u: FloatArray = d.copy()
        with np.errstate(all="ignore"):
            for _ in range(100):  # u = (d - t(u)) / c(u): converges fast for |dr/r| << 1
                c, t = self._terms(u)
                new = (d - t) / c
                step = np.abs(new - u).max() if len(u) else 0.0
                u = new
                if not step > 1e-13:  # converged (or NaN: caught below)
                    break
            c, t = self._terms(u)
            miss = np.abs(u * c + t - d).max(axis=1)
            bad = ~(np.isfinite(u).all(axis=1) & (np.abs(c[:, 0] - 1) < 0.5) & (miss < 1e-6))
        if bad.any():  # a wrong unit or sign, or a lens model postcal does not have
            i = int(np.flatnonzero(bad)[0])
            radius = float(np.hypot(*d[i]))
            what = ("radial distortion k1..k3 " + ", ".join(f"{k:g}" for k in self.radial))
            if any(self.decentering):
                what += ", decentering p1, p2 " + ", ".join(f"{p:g}" for p in self.decentering)
            raise InputError(f"{self.source}: the {what} cannot be removed at the image radius "
                             f"{radius:.1f} mm (the correction diverges or changes the radius by "
                             "half or more); give k1, k2, k3 in mm^-2, mm^-4, mm^-6 and p1, p2 in "
                             "mm^-1 of the radius in mm, or undistort the images first")
        return u

    def reduce(self, photo: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`correct` of every row, and the scale (n,) of each row to the block's camera
        constant: 1 for one camera."""
        return self.correct(xy), np.ones(len(xy))

    def default_sd(self, photo: np.ndarray) -> np.ndarray:
        """The camera's sd of an image coordinate for every row (mm; NaN: none)."""
        return np.full(len(photo), self.sd if self.sd else np.nan)

    def summary(self) -> str:
        text = (f"camera: f {self.focal_length:.3f} mm, principal point "
                f"({self.principal_point[0]:.4f}, {self.principal_point[1]:.4f}) mm, radial "
                f"k1..k3 {', '.join(f'{k:.3e}' for k in self.radial)}")
        if any(self.decentering):
            text += f", decentering p1, p2 {', '.join(f'{p:.3e}' for p in self.decentering)}"
        if any(self.affinity):
            text += f", affinity b1, b2 {', '.join(f'{b:.3e}' for b in self.affinity)}"
        return text + (f", sd {self.sd * 1000:.2f} um" if self.sd else "")


@dataclass(frozen=True)
class PhotoCameras:
    """Several cameras in one block: each photo's camera.

    The image coordinates of a photo are reduced with its own camera and then scaled to the
    camera constant f of the ``reference`` camera: x' = x f / f_photo keeps the ray
    (x, y, -f_photo) of the photo, so one camera constant serves the relative orientations.
    """

    cameras: Mapping[str, InteriorOrientation]  # camera id -> its interior orientation
    of_photo: Mapping[str, str]  # photo id -> camera id
    reference: str  # the camera whose constant the block has (the camera of most photos)

    @property
    def focal_length(self) -> float:
        return self.cameras[self.reference].focal_length

    def _camera_ids(self, photo: np.ndarray) -> np.ndarray:
        ids = np.array([self.of_photo.get(str(p), "") for p in photo], dtype=object)
        if (ids == "").any():
            lone = sorted({str(p) for p, c in zip(photo, ids) if c == ""})
            raise InputError(f"photo {', '.join(lone[:5])} has no camera")
        return ids

    def reduce(self, photo: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every row reduced with its photo's camera and scaled to the reference camera
        constant; returns the coordinates (n, 2) mm and the scale (n,) of each row."""
        ids = self._camera_ids(photo)
        out = np.empty((len(xy), 2))
        scale = np.empty(len(xy))
        for cid in np.unique(ids):
            rows = ids == cid
            cam = self.cameras[str(cid)]
            scale[rows] = self.focal_length / cam.focal_length
            out[rows] = cam.correct(np.asarray(xy)[rows]) * scale[rows, None]
        return out, scale

    def default_sd(self, photo: np.ndarray) -> np.ndarray:
        ids = self._camera_ids(photo)
        return np.array([self.cameras[str(c)].sd or np.nan for c in ids], dtype=float)

    def summary(self) -> str:
        lines = [f"{len(self.cameras)} cameras; image coordinates reduced to the camera constant "
                 f"{self.focal_length:.3f} mm of camera {self.reference} (use it as "
                 "camera.focal_length in postcal.yaml)"]
        count = Counter(self.of_photo.values())
        lines += [f"  camera {cid} ({count[cid]} photos): {cam.summary()[8:]}"
                  for cid, cam in self.cameras.items()]
        return "\n".join(lines)


def block_cameras(cameras: Mapping[str, InteriorOrientation],
                  of_photo: Mapping[str, str]) -> InteriorOrientation | PhotoCameras:
    """One camera, or the :class:`PhotoCameras` of several, the reference the camera of most
    photos (on a tie the first of them)."""
    used = [c for c in cameras if c in set(of_photo.values())]
    if len(used) == 1:
        return cameras[used[0]]
    count = Counter(of_photo.values())
    reference = max(used, key=lambda c: count[c])  # max keeps the first of a tie
    return PhotoCameras({c: cameras[c] for c in used}, dict(of_photo), reference)


def opencv_camera(fx: float, fy: float, radial: tuple[float, float, float],
                  tangential: tuple[float, float], pixel_size: float,
                  source: str) -> InteriorOrientation:
    """The camera of OpenCV's model in postcal's (the module docstring), in mm.

    OpenCV (and COLMAP's OPENCV, OpenSfM's brown, OpenMVG's pinhole_brown_t2): normalised
    coordinates u = X/Z, v = Y/Z of the camera frame (x right, y down, z forward),
    ``u_d = u c + 2 p1 u v + p2 (r^2 + 2 u^2)``, ``v_d = v c + 2 p2 u v + p1 (r^2 + 2 v^2)``,
    ``c = 1 + k1 r^2 + k2 r^4 + k3 r^6``, pixel ``x = fx u_d + cx``, ``y = fy v_d + cy``
    (docs of COLMAP's camera models, src/colmap/sensor/models.h).  With the pixel size s and the
    image point measured as x_m = (x - cx) s, y_m = -(y - cy) s (y up) the ideal point is
    (f u, -f v), f = fy s, and::

        K1 = k1 / f^2, K2 = k2 / f^4, K3 = k3 / f^6,  P1 = p2 / f, P2 = -p1 / f,
        b1 = fx / fy - 1, b2 = 0.

    The principal point is (0, 0): the reader reduces the image coordinates to cx, cy.
    """
    f = fy * pixel_size
    k1, k2, k3 = radial
    p1, p2 = tangential
    cam = InteriorOrientation(source, 1.0, pixel_size=pixel_size)
    return replace(cam, focal_length=float(f),
                   radial=(float(k1 / f ** 2), float(k2 / f ** 4), float(k3 / f ** 6)),
                   decentering=(float(p2 / f), float(-p1 / f)),
                   affinity=(float(fx / fy - 1.0), 0.0))


def camera_range(name: str) -> tuple[float, float]:
    """The allowed range of a numeric camera key (its settings rule), mm."""
    rule = rule_of(next(f for f in dataclasses.fields(InteriorOrientation) if f.name == name))
    return (float(rule.lo) if rule.lo is not None else -np.inf,
            float(rule.hi) if rule.hi is not None else np.inf)


def camera_from_mapping(data: Any, source: str, require_focal: bool = True,
                        base: InteriorOrientation | None = None) -> InteriorOrientation:
    """A :class:`InteriorOrientation` from a mapping (camera.yaml; :func:`postcal.settings.overlay`: unknown
    keys are an error, every value type- and range-checked); keys not given are ``base``'s.  A
    focal length of null is not given."""
    if isinstance(data, dict) and "cameras" in data:
        raise InputError(f"{source}: the key cameras (keys of each camera of a reconstruction) "
                         "is for a reconstruction with several cameras (COLMAP, OpenSfM, "
                         "Bundler, OpenMVG); a CSV of measurements has one camera: give its keys "
                         "at the top of the file")
    if isinstance(data, dict) and data.get("focal_length", 0) is None:
        data = {k: v for k, v in data.items() if k != "focal_length"}
    given = isinstance(data, dict) and "focal_length" in data
    if not given and base is None and require_focal:
        overlay(InteriorOrientation(source, 1.0), data, source, "camera file", skip=("source",))  # its errors first
        raise InputError(f"{source}: focal_length (mm) is missing; give the calibrated "
                         "camera constant, e.g. 'focal_length: 152.0'")
    start = replace(base, source=source) if base is not None else InteriorOrientation(source, 1.0)
    camera = overlay(start, data, source, "camera file", skip=("source",))
    distortion = ("radial", "decentering", "affinity")
    if base is not None and not (isinstance(data, dict) and any(k in data for k in distortion)):
        # the file named in messages about the distortion: where the coefficients come from
        camera = replace(camera, source=base.source)
    return camera


def camera_keys(data: Any, source: str, ids: list[str]) -> dict[str, dict[str, Any]]:
    """The keys of camera.yaml for each camera of a reconstruction: the keys at the top of the
    file, over them those of ``cameras: {<camera id>: {...}}``; every key checked, and every
    camera id of ``cameras`` one of ``ids``."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError(f"{source}: the camera file must be a mapping of keys (e.g. "
                         f"'pixel_size: 0.012'), not {type(data).__name__} {data!r:.60}")
    top = {k: v for k, v in data.items() if k != "cameras"}
    camera_from_mapping(top, source, require_focal=False)  # its errors first
    each = data.get("cameras") or {}
    if not isinstance(each, dict) or not all(isinstance(v, dict) or v is None
                                             for v in each.values()):
        raise InputError(f"{source}: cameras must map each camera id to its keys, e.g. "
                         "'cameras: {1: {pixel_size: 0.0024}}'")
    each = {str(k): v or {} for k, v in each.items()}
    unknown = sorted(set(each) - set(ids))
    if unknown:
        raise InputError(f"{source}: cameras.{unknown[0]} is not a camera of the reconstruction; "
                         f"its cameras are {', '.join(ids[:20])}")
    for cid, keys in each.items():
        camera_from_mapping(keys, f"{source}: cameras.{cid}", require_focal=False)
    return {cid: {**top, **each.get(cid, {})} for cid in ids}
