"""The simulator: blocks of independent models with a known truth.

One flight (:mod:`.layout`: strips, photos, the grid of tie points, the terrain, the truth
document) and one photogrammetry (:mod:`postcal.formation.orientation`: projection, relative
orientation, intersection), simulated to one of two depths:

- :func:`simulate` (:mod:`.photos`, what ``postcal simulate`` runs): photographs with random and
  systematic image errors, the relative orientation of every model from them, model coordinates
  by intersection, and the independent-model block adjustment with simulated control; the truth
  is the orientation errors the image errors cause.
- :func:`simulate_block` (:mod:`.models`, the model stage): models formed exactly from a given
  deformation (:func:`deform_model`: the true parameters rotate the rays and shift the image x
  before the same intersection), no photographs and no orientation; the reference the linear
  model is tested against, and what makes the sample blocks.
"""

from __future__ import annotations

from ..formation.orientation import (
    bundle_rotvecs,
    coplanarity,
    coplanarity_jacobian,
    intersect,
    project,
    relative_orientation,
    ro_errors,
)
from .layout import truth_document
from .models import BlockSpec, deform_model, simulate_block
from .photos import (
    RO,
    FlightPlan,
    Formation,
    ImageErrors,
    Layout,
    Points,
    SimSpec,
    Simulation,
    flight_of,
    image_errors,
    photo_layout,
    photo_measurements,
    postcal_yaml,
    similarity_fit,
    simulate,
    spec_from_mapping,
)

__all__ = ["RO", "BlockSpec", "FlightPlan", "Formation", "ImageErrors", "Layout", "Points", "SimSpec",
           "Simulation", "bundle_rotvecs", "coplanarity", "coplanarity_jacobian", "deform_model",
           "flight_of", "image_errors", "intersect", "photo_layout", "photo_measurements", "postcal_yaml", "project",
           "relative_orientation", "ro_errors", "similarity_fit", "simulate", "simulate_block",
           "spec_from_mapping", "truth_document"]
