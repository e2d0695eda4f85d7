"""Are the default run's statistics true?  Blocks formed from photographs, repeated over seeds.

Each block is simulated from photographs (postcal.simulation): image noise (default 5 um), the
x-parallax field of samples/photo/sim.yaml, a systematic orientation error, relative orientation
estimated per model from the noisy image coordinates, intersection and the independent-model
adjustment, control at the strip ends (``--control``: perimeter, or none: the free datum).  Each
is solved with the default run (rigorous method, no sd given: variance components estimated,
snooping on).  Printed, per parameter: the mean reported sd over the empirical sd of the
estimates (should lie in 0.7-1.4), the bias in standard errors of the mean (|mean error| /
(sd / sqrt(seeds)), within 4; a combined estimate against what the noise-free block of the same
flight estimates, over the blocks with that block's parameter set); the good tie pairs rejected
(no blunders are injected: every rejection is a false alarm; at most 0.5 %); the check-point
RMSE after correction and re-adjustment over that of the same block simulated without systematic
errors (RMS over seeds; within 1.1; not with the free datum, whose check points have no datum).

    python bench/trust.py [--seeds 16] [--strips 4] [--photos 16] [--noise 5] [--jobs 2]
                          [--control ends|perimeter|none]
"""

from __future__ import annotations

import argparse
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


# x-parallax fields (um at the 9 positions: rows top/middle/bottom, columns s/m/d): that of
# samples/photo/sim.yaml holds pb13 = pd13 - ps13 = 4 um, which control at the strip ends
# cannot separate from phi2 and pa2; "symmetric" has pd = ps in every row (pb = 0)
FIELDS = {"sample": None, "symmetric": ((8.0, 0.0, 8.0), (-5.0, 0.0, -5.0), (8.0, 0.0, 8.0))}


def spec_for(seed: int, strips: int, photos: int, noise: float, control: str = "ends",
             field: str = "sample"):
    from postcal import simulation
    from postcal.io.configfile import read_yaml

    base = simulation.spec_from_mapping(read_yaml(ROOT / "samples" / "photo" / "sim.yaml"))
    p = FIELDS[field] or base.errors.p
    return replace(base, seed=seed,
                   flight=replace(base.flight, strips=strips, photos=photos),
                   points=replace(base.points, control=control),
                   errors=replace(base.errors, noise=noise, p=p))


def true_value(name: str, truth: dict[str, float]) -> float:
    """The true value of a named parameter; a tied name (pa13: pa1 = pa3 assumed) takes the
    mean of its rows (equal in the simulated fields)."""
    if name in truth:
        return truth[name]
    kind, rows = name[:2], name[2:]
    return float(np.mean([truth[f"{kind}{r}"] for r in rows]))


def one(args: tuple) -> dict:
    warnings.simplefilter("ignore")
    import postcal
    from postcal import simulation
    from postcal.io.block import block_from_table

    free = args[4] == "none"  # the free datum: the block simulated with control, solved without
    spec = spec_for(*args[:4], "ends" if free else args[4], args[5])
    sim, clean = simulation.simulate(spec), simulation.simulate(spec.without_systematic_errors())
    cfg = postcal.config_from_mapping(simulation.postcal_yaml(spec)).with_overrides(
        camera={"image_sd": args[6]}, estimation={"snooping": args[7]},
        model={"sd_xy": args[8], "sd_z": args[8]})
    block = block_from_table(sim.block, "sim")
    t = time.perf_counter()
    control = None if free else sim.control_points()
    r = postcal.solve(block, cfg, control=control)
    seconds = time.perf_counter() - t
    truth = sim.truth["parameters"]
    est = {p.name: (p.value, p.sigma, true_value(p.name, truth)) for p in r.block.parameters
           if p.status.is_unknown}
    # a combined estimate estimates its combination (its estimand), not the parameter: the
    # true value of that is what the noise-free block of the same flight gives
    quiet = simulation.simulate(spec_for(*args[:3], 0.0, spec.points.control, args[5]))
    ref = postcal.solve(block_from_table(quiet.block, "noise-free"), cfg,
                        control=None if free else quiet.control_points())
    same = {p.name for p in ref.block.parameters if p.status.is_unknown} == set(est)
    for p in r.block.parameters:
        if p.status.is_unknown and p.estimand:
            if same:
                est[p.name] = (p.value, p.sigma, ref.block.parameter(p.name).value)
            else:  # another parameter set than the noise-free block's: no truth for it
                del est[p.name]
    out = outcome(r, est, clean.adjustment.check_rmse, seconds)
    out["same_set"] = same
    out["left_out"] = len(r.congruency.rejected) if r.congruency is not None else 0
    return out


def outcome(r, est: dict, ref_rmse, seconds: float) -> dict:
    """What one seeded run gives the summary: the estimates with sd and truth, rejections, the
    check-point RMSE after correction and of the reference, the block's variance components."""
    rec = (r.variance_components or {}).get("block")
    vc = rec.to_dict() if rec is not None else {}
    return {"est": est, "rejected": len(r.blunders), "pairs": r.counts["pairs_same_strip"]
            + r.counts["pairs_cross_strip"], "after": np.array(r.adjustment_after.check_rmse),
            "ref": np.array(ref_rmse), "seconds": seconds,
            "image_sd_mm": vc.get("image_sd_mm"), "sd_xy_m": vc.get("sd_xy_m"),
            "sd_z_m": vc.get("sd_z_m")}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--strips", type=int, default=4)
    ap.add_argument("--photos", type=int, default=16)
    ap.add_argument("--noise", type=float, default=5.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--control", choices=("ends", "perimeter", "none"), default="ends",
                    help="none: the free datum (no --control)")
    ap.add_argument("--field", choices=tuple(FIELDS), default="sample")
    ap.add_argument("--image-sd", type=float, default=None,
                    help="camera.image_sd in mm (default: estimated; 0: image noise not modelled)")
    ap.add_argument("--no-snooping", action="store_true")
    ap.add_argument("--model-sd", type=float, default=None,
                    help="model.sd_xy = sd_z in m (default: estimated)")
    a = ap.parse_args()
    jobs = [(s, a.strips, a.photos, a.noise, a.control, a.field, a.image_sd, not a.no_snooping,
             a.model_sd)
            for s in range(1, a.seeds + 1)]
    with ProcessPoolExecutor(a.jobs) as pool:
        rows = list(pool.map(one, jobs))
    print(f"{a.seeds} seeds, {a.strips} strips x {a.photos} photos, {a.noise} um image noise, "
          f"control: {a.control}, x-parallax field: {a.field}; default run (rigorous, no sd given)")
    names = list(dict.fromkeys(n for r in rows for n in r["est"]))
    print(f"{'parameter':<10} {'sd rep/emp':>10} {'bias/SE':>8} {'blocks':>7}")
    for n in names:  # over the blocks that estimate it (with a truth: see same_set)
        have = [r["est"][n] for r in rows if n in r["est"]]
        if len(have) < 3:
            continue
        err = np.array([v - t for v, _, t in have])
        rep = np.mean([sd for _, sd, _ in have])
        emp = err.std(ddof=1)
        print(f"{n:<10} {rep / emp:>10.2f} {abs(err.mean()) / (emp / np.sqrt(len(have))):>8.2f} "
              f"{len(have):>7}")
    print(f"parameter set of the noise-free block: the same in {sum(r['same_set'] for r in rows)}"
          f" of {len(rows)} blocks")
    print(f"strips left out of the block-wide solution: {sum(r['left_out'] for r in rows)} in "
          f"{sum(r['left_out'] > 0 for r in rows)} of {len(rows)} blocks")
    rej = sum(r["rejected"] for r in rows)
    pairs = sum(r["pairs"] for r in rows)
    print(f"good tie pairs rejected: {rej} of {pairs} ({100 * rej / pairs:.2f} %)")
    if all(r["after"].ndim for r in rows):  # check points need a datum: not in a free one
        after = np.sqrt(np.mean([r["after"] ** 2 for r in rows], axis=0))
        ref = np.sqrt(np.mean([r["ref"] ** 2 for r in rows], axis=0))
        print("check-point RMSE after / without systematic errors (x y z): "
              + " ".join(f"{v:.2f}" for v in after / ref))
    img = [r["image_sd_mm"] for r in rows if r["image_sd_mm"] is not None]
    if img:
        print(f"estimated image sd: median {1000 * np.median(img):.2f} um; sd X/Y "
              f"{1000 * np.median([r['sd_xy_m'] for r in rows]):.1f} mm, Z "
              f"{1000 * np.median([r['sd_z_m'] for r in rows]):.1f} mm")
    print(f"solve: median {np.median([r['seconds'] for r in rows]):.1f} s per block")


if __name__ == "__main__":
    main()
