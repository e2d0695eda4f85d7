"""``postcal simulate``: a block simulated from photographs, with its control and its truth."""

from __future__ import annotations

from pathlib import Path

import click

from ..actions import simulate
from ..actions.simulate import OUTPUTS
from ..io.outputs import OutputPlan
from ..report.text import summary
from .errors import user_errors
from .options import echo_result, force_opt, quiet_opt, setup_logging, verbose_opt


@click.command("simulate", short_help="Simulate a block from photographs, with its truth.")
@click.option("--config", "config_path", type=click.Path(dir_okay=False),
              help="sim.yaml: flight, points, errors, formation, seed (defaults for what it omits).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Folder for block.csv, control.csv, truth.json, sim.yaml, postcal.yaml.")
@click.option("--without-systematic-errors", "clean", is_flag=True,
              help="The same block, noise and seed without the systematic errors (the reference "
                   "for what post-calibration can reach).")
@force_opt
@verbose_opt
@quiet_opt
def simulate_cmd(config_path: str | None, out_dir: str, clean: bool, force: bool, verbose: int,
                 quiet: int) -> None:
    """Simulate photos, image errors, relative orientation, model formation and the block
    adjustment; write the adjusted block (input of postcal solve) and its truth.

    \b
    Examples:
      postcal simulate --config samples/photo/sim.yaml --out sim
      postcal solve sim/block.csv --config sim/postcal.yaml --method rigorous \\
          --control sim/control.csv
    """
    setup_logging(verbose, quiet)
    with user_errors():
        plan = OutputPlan([("the configuration", config_path)], force)
        plan.add("--out", out_dir, kind="dir", names=OUTPUTS)
        plan.check()  # before any work: a file in the way, an input among the outputs, no folder
        simulated = simulate.run(config_path, clean)
        out = Path(out_dir)
        with plan:  # the five files appear together, or not at all
            simulate.write_outputs(simulated, out, plan)
    sim, spec = simulated.simulation, simulated.spec
    a = sim.adjustment
    strips = spec.flight.strips
    echo_result(f"simulated {sim.block['model'].nunique()} models in {strips} "
                f"strip{'s' if strips != 1 else ''}, {len(sim.block)} rows -> {out}/\n"
                + summary(a), [out_dir])
