"""Acceptance of the direct method on blunder-free blocks (issue "Right answers by default").

A block of S strips x P photos with 1 cm planimetric and 2.5 cm height independent model
noise, no sd given (variance components estimated): how many tie pairs does data snooping
flag, how many strips does the congruency test reject, does the global test fail, and how
long does it take.  Acceptance: <= 0.3 % of the pairs flagged, <= 3 strips rejected (60 x 50),
and strip rejections within the stated error rate (1000 strips).

    python bench/trust_direct.py                     # 60 x 50 and 1000 x 50, direct method
    python bench/trust_direct.py 60 50               # one size
    python bench/trust_direct.py 60 50 rigorous      # the default method
"""

from __future__ import annotations

import sys
import tempfile
import time
import warnings
from pathlib import Path

import pandas as pd

import postcal
from postcal.io.block import block_from_table
from postcal.simulation import BlockSpec, simulate_block


def block_and_config(strips: int, photos: int, seed: int = 1, cache: bool = False,
                     sd: tuple[float, float] | None = None):
    """The simulated block and its configuration (no sd given).  ``cache``: keep the simulated
    table in the temporary directory (1000 strips take minutes to simulate)."""
    spec = BlockSpec(strips=strips, photos=photos, model_noise=(0.01, 0.025), seed=seed)
    path = Path(tempfile.gettempdir()) / f"postcal-trust-{strips}x{photos}-{seed}.pkl"
    if cache and path.exists():
        table = pd.read_pickle(path)
    else:
        table, _ = simulate_block(spec)
        if cache:
            table.to_pickle(path)
    block = block_from_table(table, f"simulated {strips}x{photos}")
    cfg = postcal.config_from_mapping({
        "camera": {"focal_length": spec.focal_length},
        "model": {"sd_xy": sd[0], "sd_z": sd[1]} if sd else {},
        "p_field": {"rows": spec.rows, "x_node": spec.x_node, "y_node": spec.y_node}})
    return block, cfg


def figures(result) -> dict:
    pairs = result.counts["pairs_same_strip"] + (
        result.counts["pairs_cross_strip"] if result.config["estimation"]["pairs"] == "all" else 0)
    cong = result.congruency
    test = result.block.global_test
    return {"pairs": pairs, "flagged": len(result.blunders),
            "flagged_share": len(result.blunders) / max(pairs, 1),
            "strips_rejected": len(cong.rejected) if cong else 0,
            # what a decision per strip at alpha (no multiple-test control) would reject
            "strips_raw_p_below_alpha": sum(1 for t in cong.per_strip.values()
                                            if t.p_value is not None and t.p_value < t.alpha)
            if cong else 0,
            "strip_tests": getattr(cong, "control", {}).get("controls") if cong else None,
            "global_test": ("none" if test is None else "not applicable" if not test.applicable
                            else "passed" if test.passed else "FAILED"),
            "components": (result.variance_components or {}).get("block")}


def run(strips: int, photos: int, method: str = "direct",
        sd: tuple[float, float] | None = None) -> dict:
    block, cfg = block_and_config(strips, photos, cache=True, sd=sd)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = postcal.solve(block, cfg, method=method)
    out = figures(result)
    out["seconds"] = time.perf_counter() - t0
    return out


def main(argv: list[str]) -> None:
    sizes = [(int(argv[0]), int(argv[1]))] if argv else [(60, 50), (1000, 50)]
    method = argv[2] if len(argv) > 2 else "direct"
    for strips, photos in sizes:
        for sd in (None, (0.01, 0.025)):
            r = run(strips, photos, method, sd=sd)
            given = "no sd given" if sd is None else f"sd given {sd}"
            vc = r["components"].to_dict() if r["components"] is not None else {}
            def pm(key: str, vc: dict = vc) -> str:
                sd_ = vc.get(f"{key}_sd")
                return f" +- {1000 * sd_:.2f}" if sd_ else ""

            comp = (f"; sd_xy {1000 * vc['sd_xy_m']:.2f}{pm('sd_xy_m')} mm, "
                    f"sd_z {1000 * vc['sd_z_m']:.2f}{pm('sd_z_m')} mm"
                    + (f", image {1000 * vc['image_sd_mm']:.2f}{pm('image_sd_mm')} um"
                       if vc.get("image_sd_mm") is not None else "")
                    + (f" (held: {', '.join(vc['held'])})" if vc.get("held") else "")
                    if "sd_xy_m" in vc else "")
            print(f"{method}, {strips} strips x {photos} photos, {given}: {r['flagged']} of {r['pairs']} pairs "
                  f"flagged ({100 * r['flagged_share']:.3f} %), {r['strips_rejected']} strips "
                  f"rejected ({r['strip_tests']}; {r['strips_raw_p_below_alpha']} with raw p < "
                  f"alpha), global test {r['global_test']}, {r['seconds']:.1f} s{comp}")


if __name__ == "__main__":
    main(sys.argv[1:])
