"""Configuration: frozen dataclasses with a comment on every field, overlaid by a mapping.

The YAML file (``postcal.yaml``) has one section per dataclass below; every key is optional and
unknown keys are an error (a misspelt key must never be silently ignored).  Reading the file is
the I/O stage's job (:func:`postcal.io.read_config`); this module only validates mappings.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from .core.parameters import RO_NAMES, parameterisation
from .errors import InputError

ANGLE_UNITS = {"rad": 1.0, "mrad": 1e3, "urad": 1e6, "mgon": 200e3 / 3.141592653589793,
               "cc": 2e6 / 3.141592653589793, "arcsec": 648000 / 3.141592653589793}


@dataclass(frozen=True)
class Camera:
    focal_length: float | None = None  # camera constant f in mm; required (here or --focal-length)
    # sd of one image coordinate (x and y) in mm, e.g. 0.005, propagated through each model's relative
    # orientation and intersection into the covariance of its coordinates (rigorous method);
    # null: estimated as a variance component; 0: image noise not modelled
    image_sd: float | None = None


@dataclass(frozen=True)
class ModelFormation:
    y_convention: str = "left"  # model Y from the left ray ("left", as the paper) or the mean of both rays ("mean")
    # sd of one model coordinate X or Y in m, the part that is independent from point to point
    # (a tie-pair discrepancy DX, DY has sqrt(2) times it); null: estimated as a variance component
    sd_xy: float | None = None
    sd_z: float | None = None  # the same for a model coordinate Z in m; null: estimated


@dataclass(frozen=True)
class PField:
    rows: int = 3  # number of p-field rows: 3 (high, nadiral, low) or 5 (adds the quarter rows)
    x_node: float | None = None  # image x of the s/d columns in mm; default: median image base f b/|h|
    y_node: float | None = None  # image y of rows 1/R in mm; default: median |y| of off-axis tie points


@dataclass(frozen=True)
class Estimation:
    pairs: str = "same-strip"  # tie pairs used block-wide: "same-strip" (the paper) or "all" (adds cross-strip pairs)
    # "auto" (largest estimable set), "auto-significant" (then insignificant ones removed, smallest
    # |t| first, by t tests at level alpha), "paper" (the 9 unknowns) or a list of names
    params: str | tuple[str, ...] = "auto"
    # a direction is estimable if its singular value exceeds this share of the largest one of the
    # full design in tangent units (rad; p/f)
    rank_tolerance: float = 0.03
    alpha: float = 0.05  # significance level of the congruency F tests
    # multiple-test control of the per-strip F tests (each strip against the rest) at level alpha:
    # "holm" (family-wise error rate: no clean strip rejected with probability 1 - alpha) or "fdr"
    # (Benjamini-Hochberg: at most a share alpha of the rejected strips is clean, on average)
    strip_tests: str = "holm"
    block_from: str = "congruent"  # strips used block-wide: "congruent" (those passing the strip test) or "all"
    correct_with: str = "block"  # parameters applied to correct each model: "block" or "strip" (its own strip's)
    snooping: bool = True  # data snooping (Baarda, with the a posteriori sigma0) of the tie pairs, direct method
    # instead of snooping: "none", or a robust reweighting of the tie pairs, "huber" or "danish"
    robust: str = "none"
    snooping_alpha: float = 0.001  # significance level of the snooping test of one tie pair (critical |w| = 3.59)
    correlation_warning: float = 0.9  # warn about estimated parameters correlated above this


@dataclass(frozen=True)
class Adjustment:
    control_sd_xy: float = 0.05  # sd of control X, Y in metres where control.csv gives no sx, sy
    control_sd_z: float = 0.05  # sd of control Z in metres where control.csv gives no sz
    max_iterations: int = 20  # Gauss-Newton iterations at most
    tolerance: float = 1e-7  # convergence: largest move of a coordinate below this share of the block extent


@dataclass(frozen=True)
class Display:
    angle_unit: str = "mgon"  # unit of angles in the printed summary (rad, mrad, urad, mgon, cc, arcsec)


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


_CHOICES = {
    ("model", "y_convention"): ("left", "mean"),
    ("estimation", "pairs"): ("same-strip", "all"),
    ("estimation", "block_from"): ("congruent", "all"),
    ("estimation", "strip_tests"): ("holm", "fdr"),
    ("estimation", "correct_with"): ("block", "strip"),
    ("estimation", "robust"): ("none", "huber", "danish"),
    ("display", "angle_unit"): tuple(ANGLE_UNITS),
}
_NULLABLE = {("camera", "focal_length"), ("camera", "image_sd"), ("p_field", "x_node"),
             ("p_field", "y_node"), ("model", "sd_xy"), ("model", "sd_z")}  # None = default
_POSITIVE = {("camera", "focal_length"), ("p_field", "x_node"), ("p_field", "y_node"),
             ("model", "sd_xy"), ("model", "sd_z"), ("adjustment", "control_sd_xy"),
             ("adjustment", "control_sd_z"),
             ("adjustment", "tolerance")}


def _unknown(key: str, known: list[str], where: str, source: str) -> InputError:
    return InputError(f"{source}: {_unknown_text(key, known, where)}")


def _unknown_text(key: str, known: list[str], where: str) -> str:
    close = difflib.get_close_matches(key, known, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"unknown key {where}{key!r}{hint}; known keys: {', '.join(known)}"


# Plausible ranges (inclusive) beyond mere positivity: a value outside is a typing error or a
# wrong unit, and would only reach the solver as an ill-conditioned system.
_RANGES: dict[tuple[str, str], tuple[float, float, str]] = {
    ("camera", "focal_length"): (1.0, 5000.0, "mm"),
    ("p_field", "x_node"): (1.0, 1000.0, "mm"),
    ("p_field", "y_node"): (1.0, 1000.0, "mm"),
    ("adjustment", "tolerance"): (1e-15, 0.1, ""),
}
_SD_RANGE = (1e-6, 1e4)  # any key named *sd*: a standard deviation (m or mm)
_MAX_ITERATIONS = 1000


def _is_sd(key: str) -> bool:
    return "sd" in key.split("_")


def _check_range(where: str, key: str, value: float, rule: tuple[float, float, str] | None,
                 zero_ok: bool = False) -> None:
    if rule is None and _is_sd(key):
        if value == 0 and zero_ok:  # an sd that may be 0 means "not modelled"
            return
        rule = (*_SD_RANGE, "")
    if rule is not None and not rule[0] <= value <= rule[1]:
        unit = f" {rule[2]}" if rule[2] else ""
        raise InputError(f"{where} must lie between {rule[0]:g} and {rule[1]:g}{unit}, not {value:g}")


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


def _check_value(sec: str, key: str, value: Any, source: str) -> Any:
    where = f"{source}: {sec}.{key}"
    if (sec, key) in _CHOICES:
        if value not in _CHOICES[(sec, key)]:
            raise InputError(f"{where} must be one of {', '.join(_CHOICES[(sec, key)])}, not {value!r}")
        return value
    if (sec, key) == ("estimation", "params"):
        if value in ("auto", "auto-significant", "paper"):
            return value
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise InputError(f"{where} must be 'auto', 'auto-significant', 'paper' or a list of "
                             "parameter names")
        return tuple(value)
    if (sec, key) == ("p_field", "rows"):
        if isinstance(value, bool) or not isinstance(value, int) or value not in (3, 5):
            raise InputError(f"{where} must be 3 or 5, not {value!r}")
        return value
    if (sec, key) == ("camera", "image_sd") and value is not None and not (isinstance(value, (int, float))
                                                     and not isinstance(value, bool) and value >= 0):
        raise InputError(f"{where} must be a number >= 0 (mm; 0: not modelled) or null (estimated), "
                         f"not {value!r}")
    if (sec, key) == ("estimation", "snooping"):
        if not isinstance(value, bool):
            raise InputError(f"{where} must be true or false, not {value!r}")
        return value
    if value is None and (sec, key) in _NULLABLE:
        return None
    if (sec, key) == ("adjustment", "max_iterations"):
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= _MAX_ITERATIONS:
            raise InputError(f"{where} must be a whole number from 1 to {_MAX_ITERATIONS}, not {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{where} must be a number, not {value!r}")
    value = float(value)
    if not np.isfinite(value):
        raise InputError(f"{where} must be a finite number, not {value}")
    if (sec, key) in _POSITIVE and not value > 0:
        raise InputError(f"{where} must be positive, not {value}")
    _check_range(where, key, value, _RANGES.get((sec, key)), zero_ok=(sec, key) not in _POSITIVE)
    if key == "rank_tolerance" and not 0 < value < 1:
        raise InputError(f"{where} must lie between 0 and 1, not {value}")
    if key == "correlation_warning" and not 0 < value <= 1:
        raise InputError(f"{where} must lie in (0, 1], not {value}")
    if key in ("alpha", "snooping_alpha") and not 0 < value < 0.5:
        raise InputError(f"{where} must lie between 0 and 0.5, not {value}")
    return value


def config_from_mapping(data: Any, base: Config | None = None, source: str = "config") -> Config:
    """Overlay a nested mapping (as read from YAML) on ``base`` (default: the defaults)."""
    cfg = base or Config()
    if data is None:
        return cfg
    if not isinstance(data, dict):
        raise InputError(f"{source}: the configuration must be a mapping of sections")
    sections = {f.name: f for f in fields(cfg)}
    unknown = [_unknown_text(str(sec), list(sections), "") for sec in data if sec not in sections]
    for sec, values in data.items():  # every unknown key at once: one run finds every misspelling
        if sec in sections and isinstance(values, dict):
            known = [f.name for f in fields(getattr(cfg, sec))]
            unknown += [f"{sec}.{k} is no longer a key; use {_MOVED[(sec, k)]}" if (sec, k) in _MOVED
                        else _unknown_text(str(k), known, f"{sec}.") for k in values if k not in known]
    if unknown:
        raise InputError(f"{source}: " + "; ".join(unknown) if len(unknown) == 1 else
                         f"{source}: {len(unknown)} unknown or moved keys:\n  " + "\n  ".join(unknown))
    for sec, values in data.items():
        current = getattr(cfg, sec)
        if values is None:
            continue
        if not isinstance(values, dict):
            raise InputError(f"{source}: section {sec!r} must be a mapping of keys")
        updates = {key: _check_value(sec, key, value, source) for key, value in values.items()}
        cfg = replace(cfg, **{sec: replace(current, **updates)})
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
        raise InputError(
            "no focal length: give camera.focal_length (mm) in the configuration or --focal-length"
        )
    return cfg.camera.focal_length


__all__ = ["Config", "Camera", "ModelFormation", "PField", "Estimation", "Adjustment", "Display",
           "config_from_mapping", "require_focal_length", "model_sd", "ANGLE_UNITS", "RO_NAMES"]
