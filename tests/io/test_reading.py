"""Every input error stops with a message naming the file, the lines or ids, and what to do."""

from __future__ import annotations

import io

import pytest

import postcal
from postcal.errors import InputError
from postcal.simulation import BlockSpec

from ..conftest import block_of, config_for

SPEC = BlockSpec(strips=2, photos=4)
_, _, GOOD = block_of(SPEC)


def read(text: str):
    return postcal.read_block(io.StringIO(text))


def lines():
    return GOOD.splitlines()


def join(rows):
    return "\n".join(rows) + "\n"


def test_good_file_reads():
    block = read(GOOD)
    assert block.n_models == 6 and block.n_strips == 2
    assert list(block.model_ids[:3]) == ["S1M01", "S1M02", "S1M03"]


def _error(text: str) -> str:
    with pytest.raises(InputError) as exc:
        read(text)
    return str(exc.value)


def test_empty_file():
    assert "empty" in _error("")


def test_header_only():
    assert "no rows" in _error(lines()[0] + "\n")


def test_missing_or_misspelt_column():
    rows = lines()
    rows[0] = rows[0].replace(",z", ",zz")  # a case difference is accepted (test_cli_conventions)
    msg = _error(join(rows))
    assert "missing column 'z'" in msg and "found 'zz'" in msg


def test_other_delimiter():
    msg = _error(GOOD.replace(",", ";"))
    assert "delimiter" in msg


def test_decimal_comma_in_comma_file():
    rows = lines()
    rows[3] = rows[3].replace(".", ",", 1)
    msg = _error(join(rows))
    assert "decimal point" in msg


def test_non_numeric_coordinate_names_line():
    rows = lines()
    parts = rows[4].split(",")
    parts[5] = "12a.5"
    rows[4] = ",".join(parts)
    msg = _error(join(rows))
    assert "line 5" in msg and "column y" in msg and "12a.5" in msg


@pytest.mark.parametrize("value", ["inf", "nan", ""])
def test_infinite_or_missing_coordinate(value):
    rows = lines()
    parts = rows[6].split(",")
    parts[6] = value
    rows[6] = ",".join(parts)
    msg = _error(join(rows))
    assert "line 7" in msg and ("finite" in msg or "not a number" in msg)


def test_duplicate_model_point():
    rows = lines()
    rows.append(rows[5])
    msg = _error(join(rows))
    assert "duplicate (model, point)" in msg and f"line {len(rows)}" in msg


def test_model_with_one_projection_centre():
    rows = [r for r in lines() if not r.startswith("S1,S1M02,S1P02,pc")]
    msg = _error(join(rows))
    assert "S1M02 (1)" in msg and "exactly two rows of kind pc" in msg


def test_consecutive_models_share_no_photo():
    rows = [r.replace("S1,S1M02,S1P02,pc", "S1,S1M02,S1P99,pc") for r in lines()]
    rows = [r.replace("S1,S1M01,S1P02,pc", "S1,S1M01,S1P98,pc") for r in rows]
    msg = _error(join(rows))
    assert "S1M01 and S1M02 share 0" in msg


def test_photo_in_two_strips():
    rows = [r.replace("S2,S2M01,S2P01,pc", "S2,S2M01,S1P01,pc") for r in lines()]
    msg = _error(join(rows))
    assert "S1P01" in msg and "different strips" in msg


def test_strip_of_one_model():
    rows = [r for r in lines() if not (r.startswith("S2,S2M02") or r.startswith("S2,S2M03"))]
    msg = _error(join(rows))
    assert "S2M01" in msg and "alone in its strip" in msg


def test_model_in_two_strips():
    rows = lines()
    i = next(k for k, r in enumerate(rows) if r.startswith("S1,S1M02,T"))
    rows[i] = rows[i].replace("S1,S1M02", "S2,S1M02", 1)
    assert "more than one strip" in _error(join(rows))


def test_unknown_kind():
    rows = lines()
    rows[3] = rows[3].replace(",tie,", ",tei,")
    msg = _error(join(rows))
    assert "line 4" in msg and "'tei'" in msg


def test_point_above_the_base():
    rows = lines()
    parts = rows[3].split(",")
    parts[6] = "5000.0"
    rows[3] = ",".join(parts)
    block = read(join(rows))
    with pytest.raises(InputError, match="above the base.*line 4"):
        postcal.solve(block, config_for(SPEC), method="direct")


def test_zero_base():
    rows = lines()
    pc = [i for i, r in enumerate(rows) if r.startswith("S1,S1M01,") and ",pc," in r]
    a = rows[pc[0]].split(",")
    b = rows[pc[1]].split(",")
    b[4:7] = a[4:7]
    rows[pc[1]] = ",".join(b)
    with pytest.raises(InputError, match="zero base"):
        postcal.solve(read(join(rows)), config_for(SPEC), method="direct")


def test_missing_focal_length():
    with pytest.raises(InputError, match="focal length"):
        postcal.solve(read(GOOD), postcal.Config(), method="direct")


def test_no_tie_pairs():
    rows = [lines()[0]] + [r for r in lines()[1:] if r.startswith("S1,S1M01") or
                           r.startswith("S1,S1M02")]
    rows = [r if ",pc," in r or r == lines()[0] else r.replace(",T", ",X" + r.split(",")[1] + "_")
            for r in rows]
    with pytest.raises(InputError, match="no tie pairs"):
        postcal.solve(read(join(rows)), config_for(SPEC), method="direct")


def test_single_model_points_are_kept_and_noted():
    block = read(GOOD)
    result = postcal.solve(block, config_for(SPEC), method="direct")
    lone = [d for d in result.diagnostics if d.code == "data.single-model-points"]
    assert len(lone) == 1 and "8 model points seen in one model only" in lone[0].text
    assert len(lone[0].ids) == 8  # the points named
    # 3 rows at both ends of 2 strips, less the 2 x 2 side-overlap points seen by both strips
    assert result.counts["points_in_one_model"] == 8
    assert result.corrections.shape == (block.kind.size, 3)


@pytest.mark.parametrize("mapping, text", [
    ({"camera": {"focal_lenght": 152}}, "did you mean 'focal_length'"),
    ({"estimation": {"pairs": "cross"}}, "must be one of same-strip, all"),
    ({"estimation": {"params": ["phi1", "omega9"]}}, "unknown parameter 'omega9'"),
    ({"estimation": {"params": ["pa1", "pd1", "ps1"]}}, "not independent"),
    ({"camera": {"focal_length": -1}}, "must be positive"),
    ({"p_field": {"rows": 4}}, "must be 3 or 5"),
    ({"cameras": {}}, "did you mean 'camera'"),
])
def test_config_errors(mapping, text):
    with pytest.raises(InputError, match=text):
        postcal.config_from_mapping(mapping)


def test_a_ground_point_with_a_photo_id_is_refused_by_line():
    """A tie point renamed to a photo's id would be merged with the projection centre (and the
    adjustment fail with another diagnosis): refused, naming the point and its lines."""
    rows = lines()
    head = rows[0].split(",")
    pk, kk = head.index("point"), head.index("kind")
    mk = head.index("model")
    photo = next(r.split(",")[pk] for r in rows[1:] if r.split(",")[kk] == "pc")
    its = {r.split(",")[mk] for r in rows[1:] if r.split(",")[pk] == photo}
    seen: dict[str, set[str]] = {}
    for r in rows[1:]:
        seen.setdefault(r.split(",")[pk], set()).add(r.split(",")[mk])
    tie = next(r.split(",")[pk] for r in rows[1:] if r.split(",")[kk] in ("tie", "")
               and not seen[r.split(",")[pk]] & its)  # not in the photo's models
    swapped = [rows[0]] + [",".join(photo if i == pk and c == tie else c
                                    for i, c in enumerate(r.split(","))) for r in rows[1:]]
    msg = _error(join(swapped))
    want = [i + 2 for i, r in enumerate(rows[1:]) if r.split(",")[pk] == tie]
    assert f"point {photo} (kind " in msg and "has the id of a photo" in msg, msg
    assert f"line {want[0]}" in msg, (msg, want)
