"""Configuration: frozen dataclasses with a comment on every field, overlaid by a mapping.

The YAML file (``postcal.yaml``) has one section per dataclass below; every key is optional and
unknown keys are an error (a misspelt key must never be silently ignored).  Reading the file is
the I/O stage's job (:func:`postcal.io.read_config`); this module only validates mappings.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from .core.parameters import RO_NAMES, parameterisation
from .errors import InputError
from .settings import key, overlay

ANGLE_UNITS = {"rad": 1.0, "mrad": 1e3, "urad": 1e6, "mgon": 200e3 / 3.141592653589793,
               "cc": 2e6 / 3.141592653589793, "arcsec": 648000 / 3.141592653589793}


SD = {"lo": 1e-6, "hi": 1e4}  # a standard deviation: below or above is a wrong unit or a typing error


FOCAL_LENGTH = {"lo": 1.0, "hi": 5000.0, "unit": "mm"}  # the camera constant: the range of both camera types
IMAGE_SD = {"lo": 1e-6, "hi": 0.1, "unit": "mm"}  # camera.image_sd: a few um
# the sd of a measured image coordinate (the camera file's sd, the sd column of the measurements
# and the image_sd column that postcal form writes from them): up to 1 mm (a coarse scan)
MEASUREMENT_SD = {"lo": 1e-6, "hi": 1.0, "unit": "mm"}


# The camera section of postcal.yaml: what the adjustment needs of the camera.  The camera file
# of postcal form (camera.yaml: principal point, radial distortion, a default sd of the
# measurements) is postcal.formation.camera.InteriorOrientation, a type of its own: one type
# for both would let each file accept the other's keys and write them into the results.
@dataclass(frozen=True)
class Camera:
    # camera constant f in mm; required (here or --focal-length)
    focal_length: float | None = key(None, **FOCAL_LENGTH)
    # sd of one image coordinate (x and y) in mm, e.g. 0.005, propagated through each model's relative
    # orientation and intersection into the covariance of its coordinates (rigorous method);
    # null: estimated as a variance component; 0: image noise not modelled
    image_sd: float | None = key(None, **IMAGE_SD, zero="not modelled",
                                 why="(an image sd is a few micrometres, 0.002 to 0.01 mm; more is "
                                     "a wrong unit)")


@dataclass(frozen=True)
class ModelFormation:
    # model Y from the left ray ("left", as the paper) or the mean of both rays ("mean")
    y_convention: str = key("left", choices=("left", "mean"))
    # sd of one model coordinate X or Y in m, the part that is independent from point to point
    # (a tie-pair discrepancy DX, DY has sqrt(2) times it); null: estimated as a variance component
    sd_xy: float | None = key(None, **SD, unit="m")
    sd_z: float | None = key(None, **SD, unit="m")  # the same for a model coordinate Z in m; null: estimated


@dataclass(frozen=True)
class PField:
    rows: int = key(3, choices=(3, 5))  # number of p-field rows: 3 (high, nadiral, low) or 5 (adds the quarter rows)
    # image x of the s/d columns in mm; default: median image base f b/|h|
    x_node: float | None = key(None, lo=1.0, hi=1000.0, unit="mm")
    # image y of rows 1/R in mm; default: median |y| of off-axis tie points
    y_node: float | None = key(None, lo=1.0, hi=1000.0, unit="mm")


def _params(value: Any, where: str) -> str | tuple[str, ...]:
    if value in ("auto", "auto-significant", "paper"):
        return str(value)
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise InputError(f"{where} must be 'auto', 'auto-significant', 'paper' or a list of "
                         "parameter names")
    return tuple(value)


@dataclass(frozen=True)
class Estimation:
    # tie pairs used block-wide: "same-strip" (the paper) or "all" (adds cross-strip pairs)
    pairs: str = key("same-strip", choices=("same-strip", "all"))
    # "auto" (largest estimable set), "auto-significant" (then insignificant ones removed, smallest
    # |t| first, by t tests at level alpha), "paper" (the 9 unknowns) or a list of names
    params: str | tuple[str, ...] = key("auto", parse=_params)
    # a direction is estimable if its singular value exceeds this share of the largest one of the
    # full design in tangent units (rad; p/f)
    rank_tolerance: float = key(0.03, lo=0.0, hi=1.0, open=(True, True))
    alpha: float = key(0.05, lo=0.0, hi=0.5, open=(True, True))  # significance level of the congruency F tests
    # multiple-test control of the per-strip F tests (each strip against the rest) at level alpha:
    # "holm" (family-wise error rate: no clean strip rejected with probability 1 - alpha) or "fdr"
    # (Benjamini-Hochberg: at most a share alpha of the rejected strips is clean, on average)
    strip_tests: str = key("holm", choices=("holm", "fdr"))
    # strips used block-wide: "congruent" (those passing the strip test) or "all"
    block_from: str = key("congruent", choices=("congruent", "all"))
    # parameters applied to correct each model: "block" or "strip" (its own strip's)
    correct_with: str = key("block", choices=("block", "strip"))
    snooping: bool = True  # data snooping (Baarda, with the a posteriori sigma0) of the tie pairs, direct method
    # instead of snooping: "none", or a robust reweighting of the tie pairs, "huber" or "danish"
    robust: str = key("none", choices=("none", "huber", "danish"))
    # significance level of the snooping test of one tie pair (critical |w| = 3.59)
    snooping_alpha: float = key(0.001, lo=0.0, hi=0.5, open=(True, True))
    # warn about estimated parameters correlated above this
    correlation_warning: float = key(0.9, lo=0.0, hi=1.0, open=(True, False))


@dataclass(frozen=True)
class Adjustment:
    control_sd_xy: float = key(0.05, **SD, unit="m")  # sd of control X, Y in metres where control.csv gives no sx, sy
    control_sd_z: float = key(0.05, **SD, unit="m")  # sd of control Z in metres where control.csv gives no sz
    max_iterations: int = key(20, lo=1, hi=1000)  # Gauss-Newton iterations at most
    # converged: every increment of an adjustment below this share of its sd
    convergence: float = key(0.01, lo=1e-9, hi=0.5)


@dataclass(frozen=True)
class Display:
    # unit of angles in the printed summary (rad, mrad, urad, mgon, cc, arcsec)
    angle_unit: str = key("mgon", choices=tuple(ANGLE_UNITS))


@dataclass(frozen=True)
class Config:
    camera: Camera = field(default_factory=Camera)
    model: ModelFormation = field(default_factory=ModelFormation)
    p_field: PField = field(default_factory=PField)
    estimation: Estimation = field(default_factory=Estimation)
    adjustment: Adjustment = field(default_factory=Adjustment)
    display: Display = field(default_factory=Display)

    def with_overrides(self, **sections: dict[str, Any]) -> Config:
        """A copy with some keys replaced, e.g. ``with_overrides(camera={"focal_length": 152})``."""
        return config_from_mapping(sections, base=self, source="options")

    def to_dict(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for sec in fields(self):
            obj = getattr(self, sec.name)
            out[sec.name] = {
                f.name: list(v) if isinstance(v := getattr(obj, f.name), tuple) else v
                for f in fields(obj)
            }
        return out


# keys of version 0.2 that changed meaning: one vocabulary for the sd (the sd of one model
# coordinate, whatever the method), so an old key is refused with where its value now goes
_MOVED = {
    ("estimation", "sd_xy"): "model.sd_xy (the sd of one model coordinate X, Y in m; the old key "
                             "held the sd of a discrepancy, sqrt(2) times it)",
    ("estimation", "sd_z"): "model.sd_z (the sd of one model coordinate Z in m; the old key held "
                            "the sd of a discrepancy, sqrt(2) times it)",
    ("adjustment", "sd_xy"): "model.sd_xy (the sd of one model coordinate X, Y in m)",
    ("adjustment", "sd_z"): "model.sd_z (the sd of one model coordinate Z in m)",
    ("estimation", "variance_components"): "nothing: variance components are estimated for every "
                                           "sd left null (model.sd_xy, model.sd_z, camera.image_sd)",
}


def config_from_mapping(data: Any, base: Config | None = None, source: str = "config") -> Config:
    """Overlay a nested mapping (as read from YAML) on ``base`` (default: the defaults)."""
    cfg = overlay(base or Config(), data, source, "configuration", moved=_MOVED)
    params = cfg.estimation.params
    if isinstance(params, tuple):
        try:
            parameterisation(params, cfg.p_field.rows)
        except InputError as exc:
            raise InputError(f"{source}: estimation.params: {exc}") from None
    return cfg


# starting values of the sd of a model coordinate (m) where they are estimated: only their ratio
# matters to the first solution, and the variance components replace them
START_SD_XY, START_SD_Z = 0.1, 0.15
START_IMAGE_SD = 0.005  # mm, where camera.image_sd is estimated


def model_sd(cfg: Config) -> tuple[float, float]:
    """The sd of one model coordinate (X/Y, Z) in m: as configured, or the starting values
    where they are estimated."""
    m = cfg.model
    return (START_SD_XY if m.sd_xy is None else m.sd_xy, START_SD_Z if m.sd_z is None else m.sd_z)


def require_focal_length(cfg: Config) -> float:
    """The camera constant, or an InputError that says where to give it."""
    if cfg.camera.focal_length is None:
        raise InputError.with_settings(
            "no focal length: give camera.focal_length (mm) in the configuration or {focal_length}"
        )
    return cfg.camera.focal_length


__all__ = ["Config", "Camera", "ModelFormation", "PField", "Estimation", "Adjustment", "Display",
           "config_from_mapping", "require_focal_length", "model_sd", "ANGLE_UNITS", "RO_NAMES",
           "IMAGE_SD", "MEASUREMENT_SD"]
