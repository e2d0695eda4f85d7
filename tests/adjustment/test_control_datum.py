"""What the control's geometry leaves of the datum (postcal.adjustment.control_datum.
control_geometry): height control on a line leaves the roll about it, at a point both tilts,
none the height datum; planimetric control at a point leaves the rotation about the vertical
and the scale; control over an area leaves nothing."""

from __future__ import annotations

import numpy as np
import pytest

from postcal.adjustment.control_datum import control_geometry

EXTENT = 10_000.0
FULL = (True, True, True)


def _grid(n: int = 4) -> np.ndarray:
    g = np.linspace(0.0, EXTENT, n)
    x, y = np.meshgrid(g, g)
    return np.column_stack([x.ravel() + 500_000.0, y.ravel() + 5_200_000.0,
                            np.full(x.size, 400.0)])


def _kinds(result) -> list[str]:
    return [u.kind for u in result]


def test_control_over_an_area_leaves_nothing():
    xyz = _grid()
    assert control_geometry(xyz, np.ones_like(xyz, dtype=bool), EXTENT) == ()
    # planimetric control on a line still fixes the planimetric datum (two points do)
    plan = np.zeros_like(xyz, dtype=bool)
    plan[:4, :2] = True  # the first row of the grid: x, y only
    plan[:, 2] = True  # heights everywhere
    assert control_geometry(xyz, plan, EXTENT) == ()


@pytest.mark.parametrize("azimuth", [0.0, 35.0, 90.0, 145.0])
def test_height_control_on_a_line_leaves_the_roll_about_it(azimuth):
    """Six points along one edge (the strip ends of issue 29, R01), 3 m of scatter across the
    line over 10 km: one undetermined direction, the roll, about an axis along the line through
    a point on it."""
    rng = np.random.default_rng(1)
    a = np.radians(azimuth)
    u = np.array([np.sin(a), np.cos(a)])
    t = np.linspace(0.0, EXTENT, 6)
    across = rng.normal(0.0, 3.0, t.size)
    xy = np.array([500_000.0, 5_200_000.0]) + t[:, None] * u + across[:, None] * [u[1], -u[0]]
    xyz = np.column_stack([xy, 380.0 + rng.normal(0, 10, t.size)])
    (roll,) = control_geometry(xyz, np.ones_like(xyz, dtype=bool), EXTENT)
    assert roll.kind == "roll" and roll.dimensions == 1 and "roll" in roll.what
    d = np.array(roll.direction)
    assert abs(abs(d[:2] @ u) - 1.0) < 1e-4 and d[2] == 0.0
    # the point lies on the line: its distance across it is the scatter's mean
    p = np.array(roll.point[:2]) - xy[0]
    assert abs(p @ [u[1], -u[0]] - across.mean() + across[0]) < 1e-6
    assert f"azimuth {azimuth % 180:.1f} deg" in roll.what


def test_height_control_at_one_point_leaves_both_tilts_and_none_the_height_datum():
    xyz = _grid()
    controls = np.ones_like(xyz, dtype=bool)
    controls[1:, 2] = False  # one height
    (tilts,) = control_geometry(xyz, controls, EXTENT)
    assert tilts.kind == "tilts" and tilts.dimensions == 2
    assert tilts.point == pytest.approx(tuple(xyz[0]))
    controls[:, 2] = False
    (height,) = control_geometry(xyz, controls, EXTENT)
    assert height.kind == "height" and height.dimensions == 3 and height.point is None


def test_planimetric_control_at_one_point_or_none():
    xyz = _grid()
    controls = np.zeros_like(xyz, dtype=bool)
    controls[:, 2] = True
    controls[5, :2] = True
    (rs,) = control_geometry(xyz, controls, EXTENT)
    assert rs.kind == "rotation_scale" and rs.dimensions == 2 and rs.direction == (0.0, 0.0, 1.0)
    assert rs.point[:2] == pytest.approx(tuple(xyz[5, :2]))
    controls[6, :2] = True  # a second point: determined
    assert control_geometry(xyz, controls, EXTENT) == ()
    controls[:, :2] = False
    (plan,) = control_geometry(xyz, controls, EXTENT)
    assert plan.kind == "plan" and plan.dimensions == 4


def test_single_coordinates_leave_combinations():
    """x controlled at two points, y nowhere: the shift in y and one combination of rotation
    and scale are left (2); a y at a third point fixes one more (1); a y at a fourth point off
    the diagonal fixes the last, one on the diagonal of the x points does not."""
    xyz = _grid()
    controls = np.zeros_like(xyz, dtype=bool)
    controls[:, 2] = True
    controls[[0, 15], 0] = True  # x at (0, 0) and (E, E)
    (left,) = control_geometry(xyz, controls, EXTENT)
    assert left.kind == "plan_combination" and left.dimensions == 2
    controls[3, 1] = True  # y at (E, 0)
    assert control_geometry(xyz, controls, EXTENT)[0].dimensions == 1
    diagonal = controls.copy()
    diagonal[12, 1] = True  # y at (0, E): rotation and scale trade off along the diagonal
    assert control_geometry(xyz, diagonal, EXTENT)[0].dimensions == 1
    controls[8, 1] = True  # y at (0, 2E/3)
    assert control_geometry(xyz, controls, EXTENT) == ()


def test_both_halves_of_the_datum_are_said_together():
    """One full control point: both tilts and the rotation and scale, each about it."""
    xyz = _grid()[:1]
    got = control_geometry(xyz, np.array([FULL]), EXTENT)
    assert _kinds(got) == ["tilts", "rotation_scale"]
    assert all(u.point[:2] == pytest.approx(tuple(xyz[0, :2])) for u in got)


@pytest.mark.parametrize("turn, scale, said", [
    (0.0, 1.0, None),  # an adjustment's own placement: nothing to say
    (3e-3, 1.0, "rotation +191 mgon"),  # beyond ROTATION_WARNING, below ROTATION_ERROR
    (0.0, 1.005, "scale 1.005"),  # beyond SCALE_WARNING, below SCALE_ERROR
])
def test_a_similarity_slightly_off_is_a_diagnostic_on_the_result(turn, scale, said):
    """A rotation or scale of the control beyond the warning limits but within the error
    limits is returned as a ``data.control-similarity`` record naming the control file (no
    Python warning: the house's diagnostics); one beyond the error limits is exit 2."""
    from postcal.adjustment.control_datum import similarity_check
    from postcal.errors import InputError

    own = _grid()[:, :2]
    c = own.mean(axis=0)
    R = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    ref = (own - c) @ R.T * scale + c
    found = similarity_check(own, ref, 0.05, EXTENT, "ctrl.csv")
    if said is None:
        assert found == ()
    else:
        (d,) = found
        assert d.code == "data.control-similarity" and d.text.startswith("ctrl.csv: ")
        assert said in d.text, d.text
    with pytest.raises(InputError, match="ctrl.csv: the control does not fit"):
        similarity_check(own, (own - c) * 1.05 + c, 0.05, EXTENT, "ctrl.csv")


def test_control_on_one_line_holds_the_roll_about_it(photo_sample):
    """All control on one straight line (the six control points along one edge of the block of
    samples/photo/sim.yaml): the roll about that line is not determined by the control.  It is
    held at the block's own coordinates, the summary says so by name, and the correction does
    not tilt the block (check-point height RMSE after correction 1.3 m against 1.4 m before; it
    was 11.1 m against 0.9 m, the roll adjusted from the noise)."""
    import warnings

    import postcal
    from postcal.core.block import Control

    warnings.simplefilter("ignore", postcal.PostcalWarning)
    sim, block, cfg = photo_sample
    full = sim.control_points()
    kinds = dict(zip(sim.block["point"], sim.block["kind"]))
    keep = np.array([str(p).endswith("_01") or kinds.get(p) == "check" for p in full.point_ids])
    line = Control("line.csv", full.point_ids[keep], full.xyz[keep], full.sd[keep])
    res = postcal.solve(block, cfg, control=line)
    said = [d for d in res.diagnostics if d.code == "data.control-geometry"]
    assert len(said) == 1 and "roll about the line" in said[0].text
    assert sorted(said[0].ids) == sorted(p for p in line.point_ids if str(p).endswith("_01"))
    before = res.adjustment_before.check_rmse[2]
    after = res.adjustment_after.check_rmse[2]
    assert after <= 1.5 * before, (before, after)
    # the full control: no such finding
    assert not [d for d in postcal.solve(block, cfg, control=full).diagnostics
                if d.code == "data.control-geometry"]


def test_control_the_file_lacks_or_that_fixes_no_datum_is_said_by_id(photo_sample):
    """A point of kind control that control.csv does not list is adjusted as a tie point, one
    of kind check is not evaluated, and control that cannot fix a datum (here 2 points) is not
    used: each said by id (they were silent: '25 control points tested' for 26)."""
    from postcal.adjustment.adjust import control_map
    from postcal.core.block import Control

    sim, block, cfg = photo_sample
    full = sim.control_points()
    _, _, found = control_map(block, full, cfg.adjustment)
    assert not [d for d in found if d.code.endswith("-not-in-control")
                or d.code == "data.control-not-a-datum"]
    kinds = dict(zip(sim.block["point"], sim.block["kind"]))
    gone = next(p for p in full.point_ids if kinds.get(p) == "control")
    keep = full.point_ids != gone
    less = Control("less.csv", full.point_ids[keep], full.xyz[keep], full.sd[keep])
    ctrl, _, found = control_map(block, less, cfg.adjustment)
    said = [d for d in found if d.code == "data.control-not-in-control"]
    assert len(said) == 1 and said[0].ids == (str(gone),) and "adjusted as tie points" in said[0].text
    assert len(ctrl) == int(sum(kinds.get(p) == "control" for p in full.point_ids)) - 1
    two = [i for i, p in enumerate(full.point_ids) if kinds.get(p) == "control"][:2]
    few = Control("two.csv", full.point_ids[two], full.xyz[two], full.sd[two])
    _, _, found = control_map(block, few, cfg.adjustment)
    said = [d for d in found if d.code == "data.control-not-a-datum"]
    assert len(said) == 1 and "does not fix a datum" in said[0].text and len(said[0].ids) == 2
