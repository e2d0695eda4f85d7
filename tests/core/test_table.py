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
