"""The form action (``postcal form``): read the image measurements, the camera and the flight
(strips, approximate centres, or what a reconstruction says: COLMAP binary or text, OpenSfM,
Bundler, OpenMVG), form the block, write it.

:func:`run` works out the flight from the files given and forms the block
(:func:`postcal.formation.form.form_block`, its :class:`FormResult` returned); :func:`write_outputs` writes the block,
models.csv, the residuals and the report in the caller's output plan.  A combination of
inputs that cannot form a block is a :class:`FormUsageError`: the command shows it as a usage
error of its options.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..core.block import FOCAL_LENGTH_COLUMN
from ..errors import InputError
from ..formation.camera import camera_from_mapping
from ..formation.form import FormResult, FormSettings, form_block
from ..formation.inputs import Flight, strips_from_positions
from ..io.bundler import read_bundler
from ..io.colmap import read_colmap_text
from ..io.colmap_binary import read_colmap_binary
from ..io.configfile import read_yaml
from ..io.measurements import read_centres, read_control_kinds, read_measurements, read_strips
from ..io.openmvg import read_openmvg
from ..io.opensfm import read_opensfm
from ..io.sfm import Reconstruction, find_format, to_inputs
from ..io.writers import write_csv, write_json
from .solve import PathLike

FORMATS = ("auto", "csv", "colmap", "colmap-bin", "colmap-text", "opensfm", "bundler", "openmvg")


def read_reconstruction(fmt: str, files: dict[str, Path]) -> Reconstruction:
    """The reconstruction of a format of :data:`postcal.io.sfm.FORMATS` from its files."""
    if fmt == "colmap-bin":
        return read_colmap_binary(files["cameras.bin"].parent)
    if fmt == "colmap-text":
        return read_colmap_text(files["cameras.txt"].parent)
    if fmt == "opensfm":
        return read_opensfm(files["reconstruction.json"], files["tracks.csv"])
    if fmt == "bundler":
        return read_bundler(files["bundle.out"], files["list.txt"])
    return read_openmvg(files["sfm_data.json"])


class FormUsageError(InputError):
    """Inputs that do not go together (a folder as a CSV, no camera, no flight).

    Attributes
    ----------
    param_hint : str or None
        The argument to name (``MEASUREMENTS``), None for the command as a whole.
    """

    def __init__(self, message: str, param_hint: str | None = None) -> None:
        super().__init__(message)
        self.param_hint = param_hint


# |image radius| / f of the points of an aerial frame photograph: 1.85 at the corner of a
# super-wide-angle camera (f 88 mm, 230 mm format); beyond this the focal length is wrong
WIDEST = 2.5


def _check_angle_of_view(xy: np.ndarray, f: float, principal: tuple[float, float],
                         source: str) -> None:
    """A focal length the image coordinates cannot have: 95 % of the points farther than
    :data:`WIDEST` f from the principal point (an angle of view no frame camera has; a camera
    constant in cm, or 10 times too small) is an InputError naming the camera file."""
    if xy.shape[0] == 0:
        return
    r95 = float(np.percentile(np.hypot(xy[:, 0] - principal[0], xy[:, 1] - principal[1]), 95))
    if r95 > WIDEST * f:
        raise InputError(
            f"{source}: focal_length {f:g} mm does not fit the image measurements: 95 % of "
            f"them lie within {r95:.0f} mm of the principal point, {r95 / f:.1f} times f "
            f"(an angle of view of +-{np.degrees(np.arctan(r95 / f)):.0f} deg; an aerial frame "
            f"camera has at most {WIDEST:g} times f, so f of at least {r95 / WIDEST:.0f} mm); "
            "give the calibrated camera constant in mm")


def run(measurements: PathLike, camera: PathLike | None, settings: FormSettings,
        fmt: str = "auto", strips: PathLike | None = None, centres: PathLike | None = None,
        control: PathLike | None = None) -> FormResult:
    """Read the measurements (a CSV, or a reconstruction: ``fmt`` one of :data:`FORMATS`,
    ``"auto"`` tells them apart by their files, :func:`postcal.io.sfm.find_format`), the camera,
    the strips or the approximate centres and the control, and form the block.  The files given
    override what a reconstruction says."""
    src = Path(measurements)
    if fmt not in FORMATS:
        raise FormUsageError(f"--format must be one of {', '.join(FORMATS)}, not {fmt!r}")
    kind, files = find_format(src, fmt)
    cam_data = read_yaml(camera) if camera else None
    source = str(camera or "camera.yaml")
    if kind != "csv":
        # with --strips the strips are not found from the positions (the names need not be in
        # exposure order)
        meas, cam, flight = to_inputs(read_reconstruction(kind, files), cam_data, source,
                                      find_strips=strips is None)
    else:
        if src.is_dir():
            raise FormUsageError(f"{src} is a folder; --format csv needs a file", "MEASUREMENTS")
        if camera is None:
            raise FormUsageError("--camera camera.yaml is needed (focal length, principal "
                                 "point, distortion) for a CSV of image measurements")
        cam = camera_from_mapping(cam_data, source)
        meas = read_measurements(src)
        _check_angle_of_view(meas.xy, cam.focal_length, cam.principal_point, source)
        flight = None
    centre_xyz = read_centres(centres) if centres else None
    strip_photos = read_strips(strips) if strips else None
    if flight is None:
        if strip_photos is not None:
            flight = Flight(str(strips), strip_photos, centre_xyz or {})
        elif centre_xyz is not None:
            flight = Flight(str(centres), strips_from_positions(centre_xyz, str(centres)),
                            centre_xyz, inferred=True)
        else:
            raise FormUsageError("give the strips (--strips strips.csv) or the approximate "
                                 "projection centres (--centres centres.csv)")
    else:  # a reconstruction: the files given override what it says
        if centre_xyz is not None:
            flight = replace(flight, centres=centre_xyz, up=(0.0, 0.0, 1.0))
        if strip_photos is not None:
            flight = replace(flight, source=str(strips), strips=strip_photos, inferred=False)
    kinds = read_control_kinds(control) if control else None
    result = form_block(meas, cam, flight, settings, kinds)
    # the camera constant the models were formed with, where postcal solve finds it
    return replace(result, block=result.block.assign(**{FOCAL_LENGTH_COLUMN: cam.focal_length}))


def write_outputs(result: FormResult, output: PathLike, models: PathLike,
                  residuals: PathLike | None = None, report: PathLike | None = None) -> None:
    """Write the block (``-o``), models.csv, and the residuals and the report if asked for."""
    write_csv(output, result.block)
    write_csv(models, result.models)
    if residuals:
        write_csv(residuals, result.residuals)
    if report:
        write_json(report, result.to_dict())
