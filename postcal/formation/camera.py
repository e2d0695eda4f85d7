"""The interior orientation of the camera for model formation (``postcal form``): the
camera.yaml keys, checked as settings, and the reduction of image coordinates to the principal
point free of radial distortion (docs/form.md, the camera file; step 1 of
:mod:`postcal.formation.form`).

Not :class:`postcal.config.Camera`, which differs in meaning: that is the ``camera`` section of
postcal.yaml, what the adjustment needs of the camera (the camera constant, optional there as
``--focal-length`` may give it, and the sd of an image coordinate in its stochastic model, null
estimated and 0 not modelled, up to 0.1 mm).  :class:`InteriorOrientation` is what the image
reduction needs (the camera constant required, the principal point, the radial distortion, a
default sd of the measurements up to 1 mm, the pixel size of COLMAP input) and names the file of
its distortion in messages.  One type for both would let each file accept the other's keys
(and write them into the results); the camera constant's range is the one
:data:`postcal.config.FOCAL_LENGTH`.  Reading camera.yaml is
:func:`postcal.io.measurements.read_camera`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..config import FOCAL_LENGTH, MEASUREMENT_SD
from ..core.parameters import FloatArray
from ..errors import InputError
from ..settings import key, overlay, rule_of


@dataclass(frozen=True)
class InteriorOrientation:
    """Interior orientation of the (one) camera.

    Radial distortion ``dr = k1 r^3 + k2 r^5 + k3 r^7`` (mm, r in mm) is added to the true image
    radius by the lens; :meth:`correct` removes it.
    """

    source: str  # file name for messages (the file of the radial distortion)
    focal_length: float = key(dataclasses.MISSING, **FOCAL_LENGTH)  # camera constant f, mm
    principal_point: tuple[float, float] = (0.0, 0.0)  # x0, y0 in the fiducial frame, mm
    # k1 (mm^-2), k2 (mm^-4), k3 (mm^-6); fewer: the others 0
    radial: tuple[float, float, float] = key((0.0, 0.0, 0.0), pad=True)
    # sd of an image coordinate where the measurements give none, mm
    sd: float | None = key(None, **MEASUREMENT_SD)
    pixel_size: float | None = key(None, lo=1e-5, hi=1.0, unit="mm")  # mm per pixel (COLMAP input only)

    def correct(self, xy: np.ndarray) -> np.ndarray:
        """Image coordinates (n, 2) in mm reduced to the principal point, distortion removed."""
        d: FloatArray = np.asarray(xy, dtype=float) - np.asarray(self.principal_point)
        if not any(self.radial):
            return d
        k1, k2, k3 = self.radial

        def scale(v: FloatArray) -> FloatArray:
            r2 = (v * v).sum(axis=1, keepdims=True)
            out: FloatArray = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
            return out

        u: FloatArray = d.copy()
        with np.errstate(all="ignore"):
            for _ in range(10):  # u = d / (1 + k1 r_u^2 + ...): converges fast for |dr/r| << 1
                u = d / scale(u)
            s = scale(u)
            bad = ~(np.isfinite(u).all(axis=1) & (np.abs(s[:, 0] - 1) < 0.5)
                    & (np.abs(u * s - d).max(axis=1) < 1e-6))
        if bad.any():  # a wrong unit or sign, or a lens model postcal does not have
            i = int(np.flatnonzero(bad)[0])
            radius = float(np.hypot(*d[i]))
            raise InputError(f"{self.source}: the radial distortion k1..k3 "
                             f"{', '.join(f'{k:g}' for k in self.radial)} cannot be removed at "
                             f"the image radius {radius:.1f} mm (the correction diverges or changes the radius by "
                             "half or more); give k1, k2, k3 in mm^-2, mm^-4, mm^-6 of the "
                             "radius in mm, or undistort the images first")
        return u

    def summary(self) -> str:
        return (f"camera: f {self.focal_length:.3f} mm, principal point "
                f"({self.principal_point[0]:.4f}, {self.principal_point[1]:.4f}) mm, radial "
                f"k1..k3 {', '.join(f'{k:.3e}' for k in self.radial)}"
                + (f", sd {self.sd * 1000:.2f} um" if self.sd else ""))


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
    if isinstance(data, dict) and data.get("focal_length", 0) is None:
        data = {k: v for k, v in data.items() if k != "focal_length"}
    given = isinstance(data, dict) and "focal_length" in data
    if not given and base is None and require_focal:
        overlay(InteriorOrientation(source, 1.0), data, source, "camera file", skip=("source",))  # its errors first
        raise InputError(f"{source}: focal_length (mm) is missing; give the calibrated "
                         "camera constant, e.g. 'focal_length: 152.0'")
    start = replace(base, source=source) if base is not None else InteriorOrientation(source, 1.0)
    camera = overlay(start, data, source, "camera file", skip=("source",))
    if base is not None and not (isinstance(data, dict) and "radial" in data):
        # the file named in messages about the distortion: where the coefficients come from
        camera = replace(camera, source=base.source)
    return camera
