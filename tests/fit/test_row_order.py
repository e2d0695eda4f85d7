"""The order of the file never changes a result (issue 29, R03): the rows, the models of the
strips and the strips permuted in block.csv, the rows of control.csv shuffled, every number of
report.json the same by id to 1e-9 relative; the Hutchinson probes of the variance components
drawn per id (postcal.adjustment.variance.probe_signs)."""

from __future__ import annotations

import csv
import io
import json
import random
import re
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from postcal import simulation
from postcal.actions import solve as solve_action
from postcal.adjustment.variance import N_PROBE, id_keys, probe_signs
from postcal.config import config_from_mapping

REL = 1e-9


@pytest.fixture(scope="module")
def photo_block() -> tuple[str, str, Any]:
    """samples/photo/sim.yaml made small (3 strips of 8 photos, 21 models): block.csv and
    control.csv as text, and the configuration (every variance component estimated)."""
    spec = simulation.SimSpec(seed=1)
    spec = replace(spec, flight=replace(spec.flight, strips=3, photos=8))
    sim = simulation.simulate(spec)
    return sim.block.to_csv(index=False), sim.control.to_csv(index=False), \
        config_from_mapping(simulation.postcal_yaml(spec))


def _rows(text: str) -> tuple[list[str], list[list[str]]]:
    rows = list(csv.reader(io.StringIO(text)))
    return rows[0], rows[1:]


def _text(header: list[str], rows: list[list[str]]) -> str:
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return out.getvalue()


def permuted(text: str, rng: random.Random, reverse: bool) -> str:
    """block.csv with its strips in reverse order (``reverse``), or with the models of the
    strips interleaved at random; each model's rows shuffled.  Only the order of the models
    within a strip (the flight order, which defines each model's left and right photo) is
    kept."""
    header, rows = _rows(text)
    si, mi = header.index("strip"), header.index("model")
    strips: dict[str, dict[str, list[list[str]]]] = {}
    for r in rows:
        strips.setdefault(r[si], {}).setdefault(r[mi], []).append(r)
    seqs = [list(models.values()) for models in strips.values()]
    order: list[list[list[str]]] = []
    if reverse:
        order = [m for s in seqs[::-1] for m in s]
    else:
        pos = [0] * len(seqs)
        while left := [i for i, s in enumerate(seqs) if pos[i] < len(s)]:
            k = rng.choice(left)
            order.append(seqs[k][pos[k]])
            pos[k] += 1
    out = []
    for model in order:
        model = list(model)
        rng.shuffle(model)
        out += model
    return _text(header, out)


def _shuffled(text: str, rng: random.Random) -> str:
    header, rows = _rows(text)
    rng.shuffle(rows)
    return _text(header, rows)


def _report(block: str, control: str, cfg: Any) -> dict[str, Any]:
    solved = solve_action.run(io.StringIO(block), cfg, control=io.StringIO(control))
    return json.loads(json.dumps(solved.report()))


def canonical(report: dict[str, Any]) -> dict[str, Any]:
    """The report with its lists of rows in an order of their own: the sampled tie pairs of
    the figures by strip and position, the blunders by point and models, the warnings sorted.
    The file names (in ``source`` fields and at the start of messages) are left out."""
    rep = json.loads(json.dumps(report))
    pairs = rep.get("figures", {}).get("pairs")
    if pairs:
        order = sorted(range(len(pairs["x"])), key=lambda i: (pairs["strip"][i], pairs["x"][i],
                                                              pairs["y"][i]))
        for k, v in pairs.items():
            if isinstance(v, list):
                pairs[k] = [v[i] for i in order]
    rep["blunders"] = sorted(rep.get("blunders", []), key=lambda b: (b["point"], b["models"]))
    rep["warnings"] = sorted(re.sub(r"^<[a-z]+>: ", "", w) for w in rep.get("warnings", []))

    def drop_sources(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: drop_sources(v) for k, v in x.items() if k != "source"}
        if isinstance(x, list):
            return [drop_sources(v) for v in x]
        return x

    out: dict[str, Any] = drop_sources(rep)
    return out


def numbers(x: Any, path: str = "", scale: float = 0.0) -> list[tuple[str, Any, float, float]]:
    """(path, value, unit of its last written digit, scale) of every leaf; keys in sorted
    order.  ``scale``: what the number is measured against besides itself, the sd of a
    parameter's value and 1 for its t (value / sd): a value near 0 is compared to 1e-9 of its
    sd, as one far from 0 is to 1e-9 of itself."""
    if isinstance(x, dict):
        sd = x.get("sigma") if isinstance(x.get("value"), float) else None
        scales = {"value": sd, "t": 1.0} if isinstance(sd, float) else {}
        return [n for k in sorted(x) for n in numbers(x[k], f"{path}.{k}", scales.get(k, 0.0))]
    if isinstance(x, list):
        return [n for i, v in enumerate(x) for n in numbers(v, f"{path}[{i}]")]
    if isinstance(x, float):
        m = re.fullmatch(r"-?\d+(?:\.(\d+))?(?:e([-+]?\d+))?", repr(x))
        assert m, repr(x)
        return [(path, x, 10.0 ** -(len(m.group(1) or "") - int(m.group(2) or 0)), scale)]
    return [(path, x, 0.0, 0.0)]


# lengths that are differences of ground coordinates (a check point's error, a control or
# tie residual, their RMS): they agree to the last bit of the coordinates only, 9.3e-10 m at a
# northing of 5,200 km, which is 2.8e-7 of a 3.3 mm error.  Measured over 5 blocks x 3 orders:
# such a difference is at most one ulp of the coordinate; every other number (parameters, sd,
# sigma0, variance components and their iterations, correlations, tests) within 1e-9 relative
COORDINATE_DIFFERENCES = re.compile(
    r"\.(errors|control_residuals|residual|residual_rms|rms_(before|after)|rmse(_before|_after)?)[.\[]")


def differences(a: dict[str, Any], b: dict[str, Any], floor: float) -> list[str]:
    """Where two reports differ: another structure or text, or a number by more than
    :data:`REL` relative (a rounded number also by a flip of its last written digit, a
    difference of coordinates also by ``floor``, m)."""
    na, nb = numbers(canonical(a)), numbers(canonical(b))
    if [n[0] for n in na] != [n[0] for n in nb]:
        return [f"other fields: {sorted({n[0] for n in na} ^ {n[0] for n in nb})[:5]}"]
    bad = []
    for (path, va, ua, sa), (_, vb, ub, _) in zip(na, nb):
        if isinstance(va, float) and isinstance(vb, float):
            scale = max(abs(va), abs(vb), sa)
            unit = min(ua, ub)  # of a rounded number (the shorter of two may end in a 0)
            unit = unit if unit > 1e-12 * scale else 0.0
            allowed = REL * scale + 1.01 * unit
            if COORDINATE_DIFFERENCES.search(path):
                allowed += floor
            if abs(va - vb) > allowed:
                bad.append(f"{path}: {va!r} against {vb!r} ({abs(va - vb) / scale:.2g} relative)")
        elif va != vb:
            bad.append(f"{path}: {va!r} against {vb!r}")
    return bad


def test_the_comparison_can_fail():
    """2e-9 relative in a full-precision number, a flip of two in a rounded one, another text,
    a moved pair, a parameter moved by 2e-9 of its sd: found; a flip of one in the last digit,
    a reordered list of pairs, a parameter near 0 moved by 1e-11 of its sd: not."""
    a = {"x": 0.1234567890123, "r": 0.5481, "warnings": ["b", "a"], "check": {"errors": {"P": [1e-3]}},
         "figures": {"pairs": {"x": [1.0, 2.0], "y": [3.0, 4.0], "strip": ["S1", "S1"]}}}

    def edit(**kw: Any) -> dict[str, Any]:
        return {**json.loads(json.dumps(a)), **kw}

    assert differences(a, a, 0.0) == []
    assert differences(a, edit(r=0.5482), 0.0) == []
    assert differences(a, edit(warnings=["a", "b"]), 0.0) == []
    assert differences(a, edit(figures={"pairs": {"x": [2.0, 1.0], "y": [4.0, 3.0],
                                                  "strip": ["S1", "S1"]}}), 0.0) == []
    assert differences(a, edit(x=0.1234567892623), 0.0)
    assert differences(a, edit(r=0.5483), 0.0)
    assert differences(a, edit(warnings=["a", "c"]), 0.0)
    assert differences(a, edit(figures={"pairs": {"x": [1.0, 2.0], "y": [4.0, 3.0],
                                                  "strip": ["S1", "S1"]}}), 0.0)
    moved = edit(check={"errors": {"P": [1e-3 + 5e-10]}})
    assert differences(a, moved, 0.0) and not differences(a, moved, 1e-9)
    # a parameter near 0 against its sd (value 0.024 +- 4.3): 1e-9 of the sd, not of the value
    p = {"p": {"value": 0.024, "sigma": 4.3, "t": 0.024 / 4.3}}
    near = {"p": {"value": 0.024 + 3e-11, "sigma": 4.3, "t": (0.024 + 3e-11) / 4.3}}
    far = {"p": {"value": 0.024 + 1e-8, "sigma": 4.3, "t": (0.024 + 1e-8) / 4.3}}
    assert not differences(p, near, 0.0) and len(differences(p, far, 0.0)) == 2


def test_row_order_does_not_change_the_report(photo_block):
    """The rigorous default with control (every variance component estimated from the data),
    on the block as simulated, with its strips reversed, and with its models interleaved and
    every model's and the control's rows shuffled: every number of report.json the same to
    1e-9 relative (a parameter's value and t: of its sd; the strips are adjusted together, so
    their order is the order of the joint system's rounding).  On f4d1806 the probes lay on
    the rows in file order: sigma0, the image sd and its sd moved by 1-4 % (issue 29, R03)."""
    block, control, cfg = photo_block
    coords = np.array([[float(v) for v in r[-3:]] for r in _rows(block)[1]])
    floor = 2.0 * float(np.spacing(np.abs(coords).max()))  # 2 ulp of the largest coordinate
    base = _report(block, control, cfg)
    assert base["variance_components"]["block"]["estimated"] == ["xy", "z", "image"]
    for k, reverse in enumerate((True, False)):
        rng = random.Random(k)
        other = _report(permuted(block, rng, reverse), _shuffled(control, rng), cfg)
        bad = differences(base, other, floor)
        assert not bad, f"{'strips reversed' if reverse else 'rows shuffled'}: {len(bad)} " \
                        f"numbers differ: {bad[:5]}"


def test_probes_follow_the_ids_not_the_positions():
    """The sign of an equation depends on its model, point and axis ids only: the probes of
    permuted rows are the same rows permuted; another seed or id gives other signs; the signs
    are balanced and uncorrelated between probes (64 probes of 3,020 equations)."""
    models = id_keys(np.array([f"M{i // 10}" for i in range(1000)]))
    points = id_keys(np.array([f"P{i}" for i in range(1000)]))
    ctrl_pts, axis = points[:20], np.arange(20) % 3
    g = probe_signs(models, points, ctrl_pts, axis)
    assert g.shape == (3020, N_PROBE) and set(np.unique(g)) == {-1.0, 1.0}
    perm = np.random.default_rng(0).permutation(1000)
    gp = probe_signs(models[perm], points[perm], ctrl_pts[::-1], axis[::-1])
    eq = (3 * perm[:, None] + np.arange(3)).ravel()
    assert np.array_equal(gp[:3000], g[eq]) and np.array_equal(gp[3000:], g[3000:][::-1])
    assert np.mean(probe_signs(models, points, ctrl_pts, axis, seed=1) != g) == pytest.approx(0.5, abs=0.02)
    assert abs(g.mean()) < 0.01
    corr = np.corrcoef(g.T)[np.triu_indices(N_PROBE, 1)]
    assert np.abs(corr).max() < 4.5 / np.sqrt(g.shape[0])  # 4.5 sd: 2,016 pairs of probes
    # the keys are the text's, the same on every machine and in every process
    assert id_keys(np.array(["P001_01"]))[0] == id_keys(np.array(["P001_01"], dtype=object))[0]
    assert int(id_keys(np.array(["P001_01"]))[0]) == int.from_bytes(
        __import__("hashlib").blake2b(b"P001_01", digest_size=8).digest(), "little")
