"""``postcal form``: from image measurements to a block (relative orientation, residual tests,
intersection, placement), written in the block.csv schema with the per-model RO statistics."""

from __future__ import annotations

from pathlib import Path

import click

from ..actions import form
from ..formation.form import FormSettings
from ..io.outputs import OutputPlan
from .errors import user_errors
from .options import echo_result, force_opt, one_stdin, quiet_opt, setup_logging, verbose_opt


@click.command("form", short_help="Form a block.csv from image measurements (CSV, COLMAP, OpenSfM, "
                                  "Bundler, OpenMVG).")
@click.argument("measurements", type=click.Path(exists=False, allow_dash=False))
@click.option("--camera", "camera_path", type=click.Path(dir_okay=False),
              help="camera.yaml: focal_length, principal_point [x0, y0], radial [k1, k2, k3], "
                   "decentering [p1, p2], affinity [b1, b2], sd (mm); pixel_size (mm) for a "
                   "reconstruction, 'cameras:' for its cameras one by one.")
@click.option("-o", "--output", type=click.Path(dir_okay=False, allow_dash=True), required=True,
              help="The block (block.csv schema, with the pc rows); '-' = stdout.")
@click.option("--format", "fmt", type=click.Choice(list(form.FORMATS)), default="auto",
              show_default=True,
              help="MEASUREMENTS is a CSV (photo, point, x, y[, sd]) or a reconstruction: COLMAP "
                   "(colmap: binary or text, colmap-bin, colmap-text: a folder), OpenSfM "
                   "(reconstruction.json + tracks.csv), Bundler (bundle.out + list.txt), "
                   "OpenMVG (sfm_data.json); auto tells them apart by their files.")
@click.option("--strips", "strips_path", type=click.Path(dir_okay=False),
              help="strips.csv: strip, photo; each strip's photos in flight order (without it "
                   "a reconstruction's strips follow from its capture times and positions).")
@click.option("--centres", "centres_path", type=click.Path(dir_okay=False),
              help="centres.csv: photo, x, y, z (m): approximate projection centres; without "
                   "--strips the strips are found from them.")
@click.option("--control", "control_path", type=click.Path(dir_okay=False),
              help="control.csv (as for postcal adjust, optional column kind: control | check): "
                   "marks those points in the block; places a chained block on the control.")
@click.option("--placement", type=click.Choice(["auto", "centres", "chain"]), default="auto",
              show_default=True, help="Models on the approximate centres, or chained along the "
                                      "strips (auto: centres when every photo has one).")
@click.option("--y-convention", type=click.Choice(["left", "mean"]), default="left",
              show_default=True, help="Model Y from the left ray or the mean of both.")
@click.option("--alpha", type=float, default=0.001, show_default=True,
              help="Level of the RO residual test of one model.")
@click.option("--no-snooping", is_flag=True, help="Keep every point (no RO residual test).")
@click.option("--models", "models_path", type=click.Path(dir_okay=False),
              help="Per-model RO statistics [default: models.csv beside -o].")
@click.option("--residuals", "residuals_path", type=click.Path(dir_okay=False),
              help="Per-point RO residuals: model, point, left, right, py (um), normalised, "
                   "redundancy, rejected.")
@click.option("--report", "report_path", type=click.Path(dir_okay=False, allow_dash=True),
              help="JSON report: RO sigma0, per-model statistics, rejected points.")
@force_opt
@verbose_opt
@quiet_opt
def form_cmd(measurements: str, camera_path: str | None, output: str, fmt: str,
             strips_path: str | None, centres_path: str | None, control_path: str | None,
             placement: str, y_convention: str, alpha: float, no_snooping: bool,
             models_path: str | None, residuals_path: str | None, report_path: str | None,
             force: bool, verbose: int, quiet: int) -> None:
    """Form the models of a block from the image measurements MEASUREMENTS: relative
    orientation per model by least squares, residual tests, intersection, placement; write the
    block (input of postcal adjust and postcal solve) and models.csv.

    \b
    Examples:
      postcal form measurements.csv --camera camera.yaml --centres centres.csv -o block.csv \\
          --control control.csv
      postcal form measurements.csv --camera camera.yaml --strips strips.csv -o block.csv
      postcal form colmap/sparse/0 --camera camera.yaml -o block.csv --placement chain
      postcal form odm_project/opensfm --camera camera.yaml -o block.csv
      postcal form bundle/bundle.out --camera camera.yaml -o block.csv --strips strips.csv
      postcal form reconstruction/sfm_data.json --camera camera.yaml -o block.csv
    """
    setup_logging(verbose, quiet)
    one_stdin(("MEASUREMENTS", measurements), ("--camera", camera_path), ("--strips", strips_path),
              ("--centres", centres_path), ("--control", control_path))
    with user_errors():
        if not 0 < alpha < 1:
            raise click.BadParameter(f"must lie between 0 and 1, not {alpha}", param_hint="--alpha")
        if models_path is None:
            models_path = str((Path(".") if output == "-" else Path(output).parent) / "models.csv")
        inputs = [("the measurements", measurements), ("the camera file", camera_path),
                  ("the strips file", strips_path), ("the centres file", centres_path),
                  ("the control file", control_path)]
        src = Path(measurements)
        # a reconstruction: the files of its folder are inputs too
        folder = src if src.is_dir() else src.parent if src.suffix in (".out", ".json") else None
        if folder is not None:
            inputs += [("a file of the measurements", str(p)) for p in folder.iterdir()
                       if p.is_file()]
        plan = OutputPlan(inputs, force)
        for option, path in (("-o", output), ("--models", models_path),
                             ("--residuals", residuals_path), ("--report", report_path)):
            plan.add(option, path)
        plan.check()  # every output before any work
        if not src.exists():
            raise click.BadParameter(f"{src}: no such file or folder", param_hint="MEASUREMENTS")
        settings = FormSettings(y_convention=y_convention, alpha=alpha, snooping=not no_snooping,
                                placement=placement)
        try:
            result = form.run(src, camera_path, settings, fmt, strips_path, centres_path,
                              control_path)
        except form.FormUsageError as exc:  # a usage error of the options, shown as one
            if exc.param_hint:
                raise click.BadParameter(str(exc), param_hint=exc.param_hint) from None
            raise click.UsageError(str(exc)) from None
        with plan:  # the outputs appear together at the end, or not at all
            form.write_outputs(result, output, models_path, residuals_path, report_path)
    if "-" not in (output, report_path):
        echo_result(result.summary(), [output, models_path, residuals_path, report_path])
