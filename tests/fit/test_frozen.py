"""Frozen results: the estimates, sd and test statistics on three blocks, against a reference
iterated to convergence.

The scale work (fewer factorisations, other factorisations, the direct method stacked over
strips) must not change a number that a user reads.  This test solves three blocks, each with
the direct and the rigorous method, and compares every number of the results that a user reads
(parameters with sd and t, sigma0, degrees of freedom, the global and congruency tests, the
blunders and their tests, the variance components, the adjustments before and after, the check
points, every correction) with the values frozen in ``tests/data/frozen/values.json``, which were
made with every adjustment iterated to steps of 1e-7 of their sd (about 1e-9 m):

* ``samples/strip``: one strip, no control;
* ``samples/block``: 4 strips, free datum;
* ``tests/data/frozen/photo``: 4 strips of 16 photos simulated from photographs (image noise,
  x-parallax field, RO bias), 26 control points and 49 check points (the rigorous method with
  control).

The default run stops an adjustment when every step is below 0.01 of its sd, so an estimate or a
coordinate agrees with the reference to 0.01 of its own sd: a parameter's value to 0.01 of its
sd (its t to 0.01), a normalised residual to 0.01, a coordinate, residual, RMS or correction to
0.01 of the sd of a model coordinate (1e-4 m: 1 cm or more in these blocks).  The sd themselves
and the test statistics (quadratic forms at the solution) agree to 1e-6 relative (with an
absolute floor of 1e-6 for correlations and redundancy numbers, 1e-14 elsewhere, for values near
zero).  Texts (notes, messages) and iteration counts are not frozen.

Regenerate, only when a change of a result is intended and explained in its commit::

    python -m tests.fit.test_frozen --regen
"""

from __future__ import annotations

import json
import math
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ..reference import FROZEN

ROOT = Path(__file__).resolve().parents[2]
DATA = FROZEN
VALUES = DATA / "values.json"

BLOCKS = {
    "strip": (ROOT / "samples/strip/block.csv", ROOT / "samples/strip/postcal.yaml", None),
    "block": (ROOT / "samples/block/block.csv", ROOT / "samples/block/postcal.yaml", None),
    "photo": (DATA / "photo/block.csv", DATA / "photo/postcal.yaml", DATA / "photo/control.csv"),
}
CASES = [(b, m) for b in BLOCKS for m in ("direct", "rigorous")]
# not results: wording, and how many iterations it took to reach the same point
SKIP = {"note", "message", "reason", "iterations", "source", "warnings", "notes", "config",
        "figures", "solver", "method"}
RTOL = 1e-6
SHARE = 0.01  # of an estimate's own sd
COORD = 1e-4  # m: 0.01 of the sd of a model coordinate
# the reference: every adjustment to steps of 1e-7 of their sd (make it with --regen)
TIGHT = {"adjustment": {"convergence": 1e-7, "max_iterations": 200}}


def _flatten(obj: Any, path: str, out: dict[str, Any]) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k not in SKIP:
                _flatten(v, f"{path}/{k}", out)
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _flatten(v, f"{path}[{i}]", out)
    elif isinstance(obj, float) and not math.isfinite(obj):
        out[path] = repr(obj)
    else:
        out[path] = obj


def snapshot(name: str, method: str, tight: bool = False) -> dict[str, Any]:
    """Every number of the result of ``method`` on block ``name`` that a user reads, by path
    (``tight``: every adjustment iterated to the reference's convergence)."""
    import postcal

    block_path, config_path, control_path = BLOCKS[name]
    block = postcal.read_block(block_path)
    config = postcal.read_config(config_path)
    if tight:
        config = config.with_overrides(**TIGHT)
    control = postcal.read_control(control_path, block) if control_path is not None else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = postcal.solve(block, config, method=method,
                            control=control if method == "rigorous" else None)
    doc = {
        "block": res.block.to_dict(),
        "strips": {k: s.to_dict() for k, s in res.strips.items()},
        "congruency": None if res.congruency is None else res.congruency.to_dict(),
        "blunders": [b.to_dict() for b in res.blunders],
        "reliability": None if res.reliability is None else res.reliability.to_dict(),
        "variance_components": None if res.variance_components is None else
        {k: v.to_dict() for k, v in res.variance_components.items()},
    }
    for which, adj in (("before", res.adjustment_before), ("after", res.adjustment_after)):
        if adj is not None:
            d = adj.to_dict()
            doc[f"adjustment_{which}"] = {k: d[k] for k in (
                "datum", "converged", "sigma0", "dof", "observations", "counts", "residual_rms",
                "check_points", "control_residuals")}
    out: dict[str, Any] = {}
    _flatten(doc, "", out)
    out["corrections"] = np.asarray(res.corrections, dtype=float).round(12).tolist()
    return out


COORDINATES = ("residual_rms", "check_points", "control_residuals", "rms_before", "rms_after")
FIRST_ORDER = ("normalised_residual",)  # a residual in units of its sd


def _tolerance(path: str, frozen: dict[str, Any]) -> float | None:
    """The absolute tolerance of an estimate or coordinate at ``path`` (None: an sd or a test
    statistic, compared relatively)."""
    if path.endswith("/value") and "/parameters/" in path:
        sigma = frozen.get(path[:-len("/value")] + "/sigma")
        return SHARE * float(sigma) if isinstance(sigma, float) else None
    if path.endswith("/t") and "/parameters/" in path:
        return SHARE
    if any(k in path for k in FIRST_ORDER):
        return SHARE
    if any(k in path for k in COORDINATES):
        return COORD
    return None


def _floor(path: str) -> float:
    if "correlations" in path or "redundancy" in path:
        return 1e-6
    return 1e-14  # angles and their sd are ~1e-5 rad: a larger floor would hide 1e-4 relative


def _differences(frozen: dict[str, Any], now: dict[str, Any]) -> list[str]:
    bad = []
    for path, want in frozen.items():
        if path not in now:
            bad.append(f"{path}: missing (frozen {want!r})")
            continue
        got = now[path]
        if path == "corrections":
            a, b = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
            if a.shape != b.shape:
                bad.append(f"corrections: shape {a.shape} against {b.shape}")
            elif not np.allclose(a, b, rtol=0, atol=COORD):
                i = int(np.argmax(np.abs(a - b)))
                bad.append(f"corrections: largest difference {np.abs(a - b).flat[i]:.3g} m")
            continue
        if isinstance(want, bool) or isinstance(got, bool) or want is None or got is None \
                or isinstance(want, str):
            if got != want:
                bad.append(f"{path}: {got!r} against frozen {want!r}")
        elif isinstance(want, (int, float)):
            tol = _tolerance(path, frozen)
            if tol is None:
                tol = RTOL * abs(want) + _floor(path)
            if not isinstance(got, (int, float)) or abs(got - want) > tol:
                bad.append(f"{path}: {got!r} against frozen {want!r}")
    return bad


@pytest.fixture(scope="module")
def frozen() -> dict[str, Any]:
    values: dict[str, Any] = json.loads(VALUES.read_text())
    return values


@pytest.mark.parametrize(("name", "method"), CASES)
def test_results_match_the_frozen_values(frozen: dict[str, Any], name: str, method: str) -> None:
    want = frozen[f"{name}/{method}"]
    assert len(want) > 50  # a real freeze, not an empty one
    bad = _differences(want, snapshot(name, method))
    assert not bad, f"{len(bad)} differences, first: " + "; ".join(bad[:8])


def test_the_comparison_can_fail(frozen: dict[str, Any]) -> None:
    """A change of 1e-5 relative in one sd, or one status, is found."""
    want = frozen["block/rigorous"]
    path = next(p for p in want if p.endswith("/sigma") and isinstance(want[p], float))
    changed = dict(want, **{path: want[path] * (1 + 1e-5)})
    assert _differences(want, changed) == [f"{path}: {changed[path]!r} against frozen {want[path]!r}"]
    status = next(p for p in want if p.endswith("/status"))
    assert _differences(want, dict(want, **{status: "fixed"}))


def main() -> None:
    if "--regen" not in sys.argv:
        sys.exit("usage: python -m tests.fit.test_frozen --regen")
    values = {f"{n}/{m}": snapshot(n, m, tight=True) for n, m in CASES}
    VALUES.write_text(json.dumps(values, indent=0, sort_keys=True) + "\n")
    print(f"{VALUES}: {sum(len(v) for v in values.values())} values")


if __name__ == "__main__":
    main()
