"""The simulate action (``postcal simulate``): read the simulation settings, simulate a block
from photographs (:func:`postcal.simulation.simulate`), write the block, its control, its truth
and the settings.

:func:`run` reads and simulates; a block the settings make degenerate is an input error naming
the settings.  :func:`write_outputs` writes the five files into a folder of the caller's output
plan.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.configfile import read_yaml
from ..io.outputs import OutputPlan
from ..io.writers import write_csv, write_json, write_yaml
from ..simulation import SimSpec, Simulation, postcal_yaml, simulate, spec_from_mapping
from .solve import PathLike

OUTPUTS = ("block.csv", "control.csv", "truth.json", "sim.yaml", "postcal.yaml")


@dataclass(frozen=True)
class Simulated:
    """A simulated block and the settings it was simulated with."""

    spec: SimSpec
    simulation: Simulation


def run(config: PathLike | None = None, clean: bool = False) -> Simulated:
    """Simulate the block of the settings ``config`` (a sim.yaml; None: the defaults), with
    ``clean`` without the systematic errors (the same block, noise and seed)."""
    spec = spec_from_mapping(read_yaml(config) if config else None,
                             str(config) if config else "defaults")
    if clean:
        spec = spec.without_systematic_errors()
    try:
        sim = simulate(spec)
    except InputError as exc:  # a degenerate simulated block: the settings are to blame
        raise InputError(f"{config or 'default settings'}: {exc}") from None
    except np.linalg.LinAlgError as exc:
        raise InputError(f"{config or 'default settings'}: the simulated block is "
                         f"degenerate for these settings ({exc}); moderate the attitudes, "
                         "positions, relief or overlaps") from None
    return Simulated(spec, sim)


def write_outputs(simulated: Simulated, out: Path, plan: OutputPlan) -> None:
    """Write the five files (:data:`OUTPUTS`) into ``out``, created (and noted in ``plan``, to
    be removed again if the run fails) if it does not exist."""
    if not out.exists():
        out.mkdir()
        plan.dir_created(out)
    sim, spec = simulated.simulation, simulated.spec
    write_csv(out / "block.csv", sim.block)
    write_csv(out / "control.csv", sim.control)
    write_json(out / "truth.json", sim.truth)
    write_yaml(out / "sim.yaml", spec.to_dict())
    write_yaml(out / "postcal.yaml", postcal_yaml(spec))
