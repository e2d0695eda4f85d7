"""The block's table without pandas (postcal.core.table) and the per-model medians of the
correction's outside-model test (postcal.core.correction.group_median), against pandas, which
did these before."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa

from postcal.core import table
from postcal.core.correction import group_median


def test_codes_are_pandas_factorize_with_ids_stripped_as_str_strip():
    raw = ["P1", "P2 ", " P1", "P3", "P2", "\x1cP4", "P4\u3000", "", "P5", "P1"]
    col = pa.chunked_array([table.strings(raw[:4]), table.strings(raw[4:])])  # two chunks
    codes, uniques = table.codes(col, strip=True)
    want, wuniq = pd.factorize(pd.Series(raw).str.strip())
    np.testing.assert_array_equal(codes, want)
    assert list(uniques) == list(wuniq)
    codes, uniques = table.codes(col)  # as written
    want, wuniq = pd.factorize(pd.Series(raw))
    np.testing.assert_array_equal(codes, want)
    assert list(uniques) == list(wuniq)
    assert set(table.SPACE) == {chr(c) for c in range(0x110000) if chr(c).isspace()}


def test_numbers_to_numpy_and_back():
    col = pa.chunked_array([table.strings(["1.5", " 2 ", "", "-3e-2"]), table.strings(["  ", "4"])])
    values, empty = table.numbers(col)
    np.testing.assert_array_equal(empty, [False, False, True, False, True, False])
    np.testing.assert_array_equal(values, [1.5, 2.0, np.nan, -0.03, np.nan, 4.0])
    bad, _ = table.numbers(pa.chunked_array([table.strings(["1", "x1", ""])]))
    np.testing.assert_array_equal(bad, [1.0, np.nan, np.nan])
    v = np.array([1.0, np.nan, 3.0, -0.0])
    arrow = table.from_numpy(v, np.isnan(v))
    assert arrow.null_count == 1
    np.testing.assert_array_equal(table.to_numpy(arrow), v)
    np.testing.assert_array_equal(table.to_numpy(arrow.slice(1, 3)), v[1:])
    out = np.zeros(4)
    table.to_numpy(pa.chunked_array([arrow.slice(0, 2), arrow.slice(2)]), out=out)
    np.testing.assert_array_equal(out, v)
    flags = table.to_numpy(table.from_numpy(np.array([True, False, True])))
    np.testing.assert_array_equal(flags, [True, False, True])


def test_group_median_is_pandas_groupby_median():
    rng = np.random.default_rng(5)
    groups = rng.integers(0, 300, 3000)
    groups[:90] = 7  # one group of more than 16 values (the sorted path)
    values = np.round(rng.normal(size=groups.size), 2)  # ties
    got = group_median(values, groups, 305)
    want = pd.Series(values).groupby(groups).median().reindex(range(305)).to_numpy()
    np.testing.assert_array_equal(got, want)
    assert np.isnan(got[300:]).all()


def test_outside_model_by_chunks_of_models_is_the_whole_computation(monkeypatch):
    """The outside-model test over chunks of whole models (rows in any order) flags the rows
    that pandas' groupby medians of the whole block flag (a row put 3 km off its model)."""
    import io
    import warnings
    from pathlib import Path

    import postcal
    from postcal.core import correction
    from postcal.core.block import KIND_PC

    path = Path(__file__).resolve().parents[2] / "samples" / "block" / "block.csv"
    frame = pd.read_csv(path, dtype=str, keep_default_na=False)
    last = frame.index[(frame["model"] != frame["model"].shift(-1)).to_numpy()]
    frame = pd.concat([frame.drop(last), frame.loc[last]])  # each model's last row at the end
    tie = np.flatnonzero((frame["kind"] == "tie").to_numpy())
    frame.iloc[tie[5], frame.columns.get_loc("x")] = str(float(frame.iloc[tie[5]]["x"]) + 3000.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        block = postcal.read_block(io.StringIO(frame.to_csv(index=False)))
    assert (np.diff(block.row_model[block.kind != KIND_PC]) < 0).any()  # rows out of model order
    monkeypatch.setattr(correction, "CHUNK_ROWS", 7)
    got = correction.outside_model(block)
    xyz = block.xyz
    left, right = xyz[block.left_pc_row], xyz[block.right_pc_row]
    base = right[:, :2] - left[:, :2]
    length = np.hypot(base[:, 0], base[:, 1])
    u = base / length[:, None]
    rows = np.flatnonzero(block.kind != KIND_PC)
    m = block.row_model[rows]
    d = xyz[rows, :2] - left[m, :2]
    s = (d * u[m]).sum(axis=1) / length[m]
    t = (d[:, 0] * -u[m, 1] + d[:, 1] * u[m, 0]) / length[m]
    half = 2.0 * float(pd.Series(np.abs(t)).groupby(m).median().median())
    ground = pd.Series(xyz[rows, 2]).groupby(m).median().reindex(range(block.n_models)).to_numpy()
    height = np.abs((left[:, 2] + right[:, 2]) / 2 - ground)
    far = ((s < -0.5) | (s > 1.5) | (np.abs(t) > half + 0.5)
           | (np.abs(xyz[rows, 2] - ground[m]) > np.maximum(height[m], 1.0)))
    want = np.zeros(block.kind.size, dtype=bool)
    want[rows] = far
    assert want.sum() >= 1
    np.testing.assert_array_equal(got, want)
