"""The flight both stages of the simulator fly, and the truth both write.

A block is ``strips`` strips of ``photos`` vertical photographs, the photos of a strip an air
base apart along the local x axis, the strips a strip spacing apart along local y; the local
frame is turned by the flight azimuth and shifted by the ground origin.  Every second strip may
be flown the other way (``alternate``): its models pair the photos in the reverse order.  The
tie points lie on a grid: one column per photo nadir, and ``rows`` lateral rows per strip (the
strip axis and its side rows, shared with the neighbouring strips), from half a spacing below
the first strip axis to half a spacing above the last.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import numpy as np

from ..core.parameters import FloatArray

Surface = Callable[[np.ndarray, np.ndarray], np.ndarray]


def heading(azimuth: float) -> np.ndarray:
    """The 2 x 2 rotation of the local strip frame to the ground (azimuth in degrees from the
    ground x axis)."""
    az = np.radians(azimuth)
    return np.array([[np.cos(az), -np.sin(az)], [np.sin(az), np.cos(az)]])


def to_ground(local: np.ndarray, rot: np.ndarray, origin: Any) -> np.ndarray:
    """Local coordinates (n, 2) or (n, 3) turned by ``rot`` (about the vertical) and shifted by
    ``origin`` (the first 2 or 3 values)."""
    g = np.array(local, dtype=float)
    g[:, :2] = g[:, :2] @ rot.T
    out: FloatArray = g + np.asarray(origin, dtype=float)[:g.shape[1]]
    return out


def flight_order(photos: int, reverse: bool) -> np.ndarray:
    """The photos of a strip (indices along local x) in the order they are flown."""
    order = np.arange(photos)
    return order[::-1] if reverse else order


def reversed_strip(alternate: bool, strip: int) -> bool:
    """Whether strip ``strip`` (0-based) is flown against the local x axis."""
    return alternate and strip % 2 == 1


def lateral_rows(rows: int, strips: int, spacing: float) -> np.ndarray:
    """Local y of the lateral tie rows of the block: ``rows - 1`` per strip and one more, strip s's
    axis at s * spacing, its side rows half a spacing off it (the rows of a side overlap shared)."""
    per_strip = rows - 1
    n_lat = per_strip * strips + 1
    lat: FloatArray = (np.arange(n_lat) / per_strip - 0.5) * spacing
    return lat


def strip_centres(photos: int, base: float, lateral: float, height: float) -> np.ndarray:
    """Local projection centres (photos, 3) of one strip, before any perturbation."""
    return np.column_stack([np.arange(photos) * base, np.full(photos, lateral),
                            np.full(photos, height)])


def flat(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Terrain without relief."""
    return np.zeros_like(x)


def terrain(rng: np.random.Generator, relief: float, cycles: tuple[float, float],
            length: float = 1.0) -> Surface:
    """A smooth random terrain of sd ``relief``: four products sin * cos, wave numbers of
    ``cycles`` (low, high) cycles per ``length`` metres.  Draws its waves from ``rng`` even for
    zero relief (then flat), so that the draws after it do not depend on the relief."""
    k = rng.uniform(*cycles, size=(4, 2)) * 2 * np.pi / length
    ph = rng.uniform(0, 2 * np.pi, size=(4, 2))

    def height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if relief == 0:
            return flat(x, y)
        # four products sin*cos of variance 1/4 each: the sum has sd 1
        waves: FloatArray = sum((np.sin(k[i, 0] * x + ph[i, 0]) * np.cos(k[i, 1] * y + ph[i, 1])
                                 for i in range(4)), np.zeros_like(x))
        z: FloatArray = relief * waves
        return z

    return height


def plain(value: Any) -> Any:
    """Tuples as lists, in nested mappings too: a spec as JSON holds it."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return [plain(v) for v in value]
    return value


def spec_dict(spec: Any) -> dict[str, Any]:
    """A (nested) dataclass spec as a plain mapping (tuples as lists)."""
    out: dict[str, Any] = plain(asdict(spec))
    return out


def truth_document(parameters: dict[str, float], focal_length: float, x_node: float,
                   y_node: float, y_convention: str, points: dict[str, list[float]], spec: Any,
                   **more: Any) -> dict[str, Any]:
    """The truth of a simulated block (truth.json): the true parameters, the camera and p-field
    geometry, the true ground points and the spec; ``more``: what only one stage knows."""
    return {"parameters": parameters, **more, "focal_length": focal_length, "x_node": x_node,
            "y_node": y_node, "y_convention": y_convention, "points": points,
            "spec": spec_dict(spec)}
