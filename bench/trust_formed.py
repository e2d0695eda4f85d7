"""Are the default run's statistics true on blocks formed from photos?  Bundle-style blocks
(one image measurement per photo and point, as COLMAP writes them), repeated over seeds.

Each block is simulated from photographs (postcal.simulation's flight, points and image error
fields): every ground point is projected once into every photo that sees it and gets one
noise draw there (default 3 um), plus the systematic x-parallax field of samples/photo/sim.yaml.
The measurements are written as a COLMAP text model (cameras.txt, images.txt, points3D.txt in
the ground frame, SIMPLE_PINHOLE), formed by ``postcal form`` (its CLI, into block.csv) and
solved by the default run (``postcal.solve``: rigorous method, no sd given, snooping on) with
the simulator's control (perimeter by default).  The two models that share a photo share its
measurements: what a plotter block (one measurement per model and point) does not have.

Truth: pa, pb the injected x errors in the model's gauge (as ``postcal simulate``); phi1 ..
kappa2 the mean over the models of the relative-orientation errors the systematic image errors
cause (orientation from the measured images against the same images without the systematic
errors, :func:`postcal.simulation.ro_errors`).

Printed per parameter: the mean reported sd over the empirical sd of the estimates (0.7-1.4),
the bias in standard errors of the mean (within 4); the check-point RMSE after correction and
re-adjustment over that of the same block formed without systematic errors and adjusted
plainly (RMS over seeds, x y z; within 1.15); the good tie pairs rejected.

    python bench/trust_formed.py [--seeds 8] [--strips 3] [--photos 10] [--noise 3] [--jobs 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
from trust import outcome  # bench/ is the script's folder: python bench/trust_formed.py

ROOT = Path(__file__).resolve().parent.parent
PIXEL = 0.01  # mm


def spec_for(seed: int, strips: int, photos: int, noise: float, control: str = "perimeter",
             pass_points: int = 0):
    from postcal import simulation
    from postcal.io.configfile import read_yaml

    base = simulation.spec_from_mapping(read_yaml(ROOT / "samples" / "photo" / "sim.yaml"))
    # the orientation bias is an instrument error: image measurements do not have it
    return replace(base, seed=seed, flight=replace(base.flight, strips=strips, photos=photos),
                   points=replace(base.points, control=control, pass_points=pass_points),
                   errors=replace(base.errors, noise=noise),
                   formation=replace(base.formation, ro_bias=(0.0,) * 5))


def measurements(spec, rng_seed: int):
    """One measurement per (photo, point) inside the format: (layout, table photo, point, x, y
    in mm) with noise and the systematic field, indices, those coordinates, and the same with the
    noise alone."""
    from postcal import simulation

    lay = simulation.photo_layout(spec, np.random.default_rng(spec.seed))
    ip, jp, true = simulation.photo_measurements(spec, lay)
    noise = np.random.default_rng(rng_seed).normal(0, spec.errors.noise / 1000, true.shape)
    random = true + noise
    meas = random + simulation.image_errors(true, spec.errors, spec.x_node, spec.y_node)
    table = pd.DataFrame({"photo": np.array(lay.photo_ids)[ip], "point": jp, "x": meas[:, 0],
                          "y": meas[:, 1]})
    return lay, table, ip, jp, meas, random


def ro_truth(spec, lay, ip, jp, meas, random) -> dict[str, float]:
    """Mean RO error of the models caused by the systematic image errors (rad)."""
    from postcal import simulation

    where = {(int(i), int(j)): r for r, (i, j) in enumerate(zip(ip, jp))}
    model, rl, rr = [], [], []
    for k, (_, il, ir) in enumerate(lay.models):
        for j in range(len(lay.point_ids)):
            a, b = where.get((il, j)), where.get((ir, j))
            if a is not None and b is not None:
                model.append(k)
                rl.append(a)
                rr.append(b)
    model_a, rl_a, rr_a = np.array(model), np.array(rl), np.array(rr)
    f, M = spec.flight.focal_length, len(lay.models)
    theta = simulation.relative_orientation(model_a, meas[rl_a], meas[rr_a], f, M)
    theta_r = simulation.relative_orientation(model_a, random[rl_a], random[rr_a], f, M)
    err = simulation.ro_errors(theta, theta_r)
    return dict(zip(simulation.RO, err.mean(axis=0).tolist()))


def write_colmap(folder: Path, spec, lay, table: pd.DataFrame) -> None:
    """The measurements as a COLMAP text model in the ground frame (pixels of PIXEL mm, y down)."""
    from scipy.spatial.transform import Rotation

    folder.mkdir(parents=True)
    f_mm = spec.flight.focal_length
    fpx, cx, cy = f_mm / PIXEL, 11500.0, 11500.0
    (folder / "cameras.txt").write_text(f"1 SIMPLE_PINHOLE 23000 23000 {fpx!r} {cx!r} {cy!r}\n")
    pts = [f"{j + 1} {float(x)!r} {float(y)!r} {float(z)!r} 128 128 128 0.5 1 0"
           for j, (x, y, z) in enumerate(lay.P)]
    (folder / "points3D.txt").write_text("\n".join(pts) + "\n")
    D = np.diag([1.0, -1.0, -1.0])  # photogrammetric camera (z back, y up) -> COLMAP
    out = []
    for i, photo in enumerate(lay.photo_ids):
        Rcw = D @ lay.R[i].T
        t = -Rcw @ lay.C[i]
        q = Rotation.from_matrix(Rcw).as_quat()
        out.append(f"{i + 1} " + " ".join(repr(float(v)) for v in (q[3], q[0], q[1], q[2], *t))
                   + f" 1 {photo}.tif")
        m = table[table["photo"] == photo]
        u, v = cx + m["x"].to_numpy() / PIXEL, cy - m["y"].to_numpy() / PIXEL
        out.append(" ".join(f"{float(a)!r} {float(b)!r} {int(p) + 1}"
                            for a, b, p in zip(u, v, m["point"])))
    (folder / "images.txt").write_text("\n".join(out) + "\n")


def formed_block(tmp: Path, spec, lay, table: pd.DataFrame, sim_control: pd.DataFrame,
                 sd_mm: float | None):
    """``postcal form`` of the COLMAP model (its CLI), read back as a block; the control with
    COLMAP's point ids."""
    import yaml
    from click.testing import CliRunner

    from postcal.cli import main
    from postcal.io.block import read_block
    from postcal.io.control import read_control

    write_colmap(tmp / "colmap", spec, lay, table)
    ids = {p: str(j + 1) for j, p in enumerate(lay.point_ids)}
    roles = dict(zip(lay.point_ids, lay.role))
    ctrl = sim_control.assign(kind=["check" if roles[p] == "check" else "control"
                                    for p in sim_control["point"]],
                              point=sim_control["point"].map(ids))
    ctrl.to_csv(tmp / "control.csv", index=False)
    cam = {"pixel_size": PIXEL}
    if sd_mm:
        cam["sd"] = sd_mm
    (tmp / "camera.yaml").write_text(yaml.safe_dump(cam))
    r = CliRunner().invoke(main, ["form", str(tmp / "colmap"), "--camera", str(tmp / "camera.yaml"),
                                  "-o", str(tmp / "block.csv"), "--control", str(tmp / "control.csv")])
    if r.exit_code != 0:
        raise RuntimeError(r.output)
    block = read_block(tmp / "block.csv")
    keep = ctrl[ctrl["point"].isin(set(block.point_ids))]
    keep.drop(columns="kind").to_csv(tmp / "control_in.csv", index=False)
    return block, read_control(tmp / "control_in.csv", block)


def true_value(name: str, truth: dict[str, float]) -> float | None:
    """The true value of a named parameter; a tied name (pa13: pa1 = pa3 assumed) takes the
    mean of its rows (equal in the simulated fields); None for a name without a truth."""
    if name in truth:
        return truth[name]
    kind, rows = name[:2], name[2:]
    if kind not in ("pa", "pb") or not all(f"{kind}{r}" in truth for r in rows):
        return None
    return float(np.mean([truth[f"{kind}{r}"] for r in rows]))


def one(args: tuple) -> dict:
    warnings.simplefilter("ignore")
    import postcal
    from postcal import simulation
    from postcal.adjustment.plain import adjust_block

    seed, strips, photos, noise, control, pass_points, image_sd, sd_mm = args
    spec = spec_for(seed, strips, photos, noise, control, pass_points)
    sim = simulation.simulate(spec)  # its control table (and errors), and the truth of pa, pb
    lay, table, ip, jp, meas, random = measurements(spec, seed + 100)
    clean_table = table.assign(x=random[:, 0], y=random[:, 1])  # the same noise, no field
    truth = dict(sim.truth["parameters"])
    truth.update(ro_truth(spec, lay, ip, jp, meas, random))
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec))
    if image_sd is not None:
        cfg = cfg.with_overrides(camera={"image_sd": image_sd})
    with tempfile.TemporaryDirectory() as d:
        block, ctrl = formed_block(Path(d) / "sys", spec, lay, table, sim.control, sd_mm)
        clean, ctrl_c = formed_block(Path(d) / "clean", spec, lay, clean_table, sim.control, sd_mm)
    t = time.perf_counter()
    r = postcal.solve(block, cfg, control=ctrl)
    seconds = time.perf_counter() - t
    ref = adjust_block(clean, ctrl_c, cfg)
    est = {p.name: (p.value, p.sigma, t) for p in r.block.parameters
           if p.status.is_unknown and (t := true_value(p.name, truth)) is not None}
    return outcome(r, est, ref.check_rmse, seconds)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--strips", type=int, default=3)
    ap.add_argument("--photos", type=int, default=10)
    ap.add_argument("--noise", type=float, default=3.0)
    ap.add_argument("--pass-points", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--control", choices=("ends", "perimeter"), default="perimeter")
    ap.add_argument("--image-sd", type=float, default=None,
                    help="camera.image_sd of the solve in mm (default: estimated)")
    ap.add_argument("--form-sd", type=float, default=None,
                    help="sd of an image coordinate given to postcal form (camera file), mm")
    a = ap.parse_args()
    jobs = [(s, a.strips, a.photos, a.noise, a.control, a.pass_points, a.image_sd, a.form_sd)
            for s in range(1, a.seeds + 1)]
    with ProcessPoolExecutor(a.jobs) as pool:
        rows = list(pool.map(one, jobs))
    print(f"{a.seeds} seeds, {a.strips} strips x {a.photos} photos, {a.noise} um image noise "
          f"(one measurement per photo and point), control: {a.control}; formed by postcal form "
          "from a COLMAP text model, default solve (rigorous)")
    names = sorted(set.intersection(*(set(r["est"]) for r in rows)), key=list(rows[0]["est"]).index)
    print(f"{'parameter':<10} {'sd rep':>10} {'sd emp':>10} {'rep/emp':>8} {'bias/SE':>8}")
    for n in names:
        err = np.array([r["est"][n][0] - r["est"][n][2] for r in rows])
        rep = np.mean([r["est"][n][1] for r in rows])
        emp = err.std(ddof=1)
        print(f"{n:<10} {rep:>10.3g} {emp:>10.3g} {rep / emp:>8.2f} "
              f"{abs(err.mean()) / (emp / np.sqrt(len(rows))):>8.2f}")
    rej = sum(r["rejected"] for r in rows)
    pairs = sum(r["pairs"] for r in rows)
    print(f"good tie pairs rejected: {rej} of {pairs} ({100 * rej / max(pairs, 1):.2f} %)")
    after = np.sqrt(np.mean([r["after"] ** 2 for r in rows], axis=0))
    ref = np.sqrt(np.mean([r["ref"] ** 2 for r in rows], axis=0))
    print("check-point RMSE after correction / formed without systematic errors (x y z): "
          + " ".join(f"{v:.2f}" for v in after / ref)
          + f"  (after {' '.join(f'{1000 * v:.1f}' for v in after)} mm)")
    img = [r["image_sd_mm"] for r in rows if r["image_sd_mm"] is not None]
    if img:
        print(f"estimated image sd: median {1000 * np.median(img):.2f} um; sd X/Y "
              f"{1000 * np.median([r['sd_xy_m'] for r in rows]):.1f} mm, Z "
              f"{1000 * np.median([r['sd_z_m'] for r in rows]):.1f} mm")
    print(f"solve: median {np.median([r['seconds'] for r in rows]):.1f} s per block")


if __name__ == "__main__":
    main()
