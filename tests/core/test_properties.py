"""Property-based tests (hypothesis): invariants of the estimate, and the reader never crashes."""

from __future__ import annotations

import io
import warnings

import numpy as np
import pandas as pd
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import postcal
from postcal.simulation import BlockSpec, simulate_block

from ..conftest import TRUE, config_for

warnings.simplefilter("ignore", postcal.PostcalWarning)
SPEC = BlockSpec(strips=3, photos=6, params=TRUE, relief=20.0, model_noise=(0.02, 0.03), seed=3)
TABLE, _ = simulate_block(SPEC)
CFG = config_for(SPEC, pairs="all")


def _solve(table: pd.DataFrame) -> dict[str, float]:
    block = postcal.read_block(io.StringIO(table.to_csv(index=False)))
    return postcal.solve(block, CFG, method="direct").block.values


REFERENCE = _solve(TABLE)


def _same(values: dict[str, float]) -> None:
    assert values.keys() == REFERENCE.keys()
    for k, v in values.items():
        assert abs(v - REFERENCE[k]) <= 1e-6 * abs(REFERENCE[k]) + 1e-9, k


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(dx=st.floats(-1e6, 1e6), dy=st.floats(-1e7, 1e7), dz=st.floats(-500, 3000),
       angle=st.floats(0, 2 * np.pi))
def test_moving_or_rotating_the_block_changes_no_parameter(dx, dy, dz, angle):
    t = TABLE.copy()
    c, s = np.cos(angle), np.sin(angle)
    x, y = t["x"].to_numpy(), t["y"].to_numpy()
    t["x"], t["y"], t["z"] = c * x - s * y + dx, s * x + c * y + dy, t["z"] + dz
    _same(_solve(t))


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_renaming_points_and_reordering_strips_changes_no_parameter(seed):
    rng = np.random.default_rng(seed)
    t = TABLE.copy()
    ids = t.loc[t["kind"] != "pc", "point"].unique()
    new = {p: f"N{i}" for i, p in enumerate(rng.permutation(ids))}
    t["point"] = t["point"].map(lambda p: new.get(p, p))
    order = rng.permutation(t["strip"].unique())
    t = pd.concat([t[t["strip"] == s] for s in order], ignore_index=True)
    _same(_solve(t))


@settings(max_examples=200, deadline=None)
@given(st.text(alphabet=st.sampled_from(list("strip,model,point,kind,xyz\n0123456789.-e;\t \"pc")),
               max_size=300))
def test_reader_never_crashes_on_malformed_text(text):
    try:
        postcal.read_block(io.StringIO(text))
    except postcal.InputError:
        pass


@settings(max_examples=60, deadline=None)
@given(row=st.integers(0, len(TABLE) - 1), col=st.sampled_from(list(TABLE.columns)),
       value=st.sampled_from(["", "x", "nan", "inf", "1e400", "-", "S1", "pc", "1,5"]))
def test_corrupting_one_cell_gives_an_input_error_or_a_result(row, col, value):
    t = TABLE.astype(str).copy()
    t.iloc[row, t.columns.get_loc(col)] = value
    text = t.to_csv(index=False)
    try:
        block = postcal.read_block(io.StringIO(text))
        postcal.solve(block, CFG, method="direct")
    except (postcal.InputError, postcal.ComputationError):
        pass
