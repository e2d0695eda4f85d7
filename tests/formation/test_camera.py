"""The camera model of postcal form: the reduction inverts the lens and sensor model with
decentering and affinity, OpenCV's model maps onto it, several cameras reduce to one camera
constant, camera files of before stay valid; and strips from capture times."""

from __future__ import annotations

import numpy as np
import pytest

from postcal.errors import InputError
from postcal.formation import inputs
from postcal.formation.camera import (
    InteriorOrientation,
    PhotoCameras,
    block_cameras,
    camera_from_mapping,
    camera_keys,
    opencv_camera,
)


def _forward(xy, k=(0.0, 0.0, 0.0), p=(0.0, 0.0), b=(0.0, 0.0), pp=(0.0, 0.0)):
    """docs/form.md: x_d = x c + p1 (r^2 + 2 x^2) + 2 p2 x y, y_d = y c + p2 (r^2 + 2 y^2)
    + 2 p1 x y, x_m = x0 + x_d + b1 x_d + b2 y_d, y_m = y0 + y_d (written out here)."""
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    c = 1 + k[0] * r2 + k[1] * r2 ** 2 + k[2] * r2 ** 3
    xd = x * c + p[0] * (r2 + 2 * x * x) + 2 * p[1] * x * y
    yd = y * c + p[1] * (r2 + 2 * y * y) + 2 * p[0] * x * y
    return np.column_stack([pp[0] + xd + b[0] * xd + b[1] * yd, pp[1] + yd])


def test_the_reduction_inverts_decentering_and_affinity():
    k, p, b, pp = (-4e-9, 2e-13, -1e-18), (3e-6, -2e-6), (2e-4, -1.5e-4), (0.012, -0.007)
    cam = InteriorOrientation("c", 152.0, pp, k, decentering=p, affinity=b)
    true = np.random.default_rng(2).uniform(-110, 110, (200, 2))
    measured = _forward(true, k, p, b, pp)
    assert np.abs(measured - true).max() > 0.03  # a distortion of tens of micrometres
    assert np.abs(cam.correct(measured) - true).max() < 1e-12
    # each term by itself: the others do not leak in
    for kw in ({"decentering": p}, {"affinity": b}):
        one = InteriorOrientation("c", 152.0, **kw)
        fwd = _forward(true, p=kw.get("decentering", (0, 0)), b=kw.get("affinity", (0, 0)))
        assert np.abs(one.correct(fwd) - true).max() < 1e-12


def test_an_absurd_decentering_names_itself():
    cam = InteriorOrientation("camera.yaml", 152.0, decentering=(0.009, 0.0))
    with pytest.raises(InputError, match=r"camera.yaml: the radial distortion k1..k3 0, 0, 0, "
                                         r"decentering p1, p2 0.009, 0 cannot be removed"):
        cam.correct(np.array([[100.0, 80.0]]))


def test_opencv_maps_onto_postcal_s_model():
    """A ray through OpenCV's model (y down, p1 with y) in pixels, measured as postcal does
    (x = (u - cx) s, y = -(v - cy) s), reduced with the mapped camera: the ray's ideal point
    (f X/Z, -f Y/Z) at f = fy s."""
    fx, fy, cx, cy, s = 15205.0, 15200.0, 11512.5, 11493.0, 0.01
    k, p = (-0.02, 0.003, 0.0005), (3e-4, -2e-4)
    uv = np.random.default_rng(3).uniform(-0.7, 0.7, (100, 2))
    u, v = uv[:, 0], uv[:, 1]
    r2 = u * u + v * v
    c = 1 + k[0] * r2 + k[1] * r2 ** 2 + k[2] * r2 ** 3
    ud = u * c + 2 * p[0] * u * v + p[1] * (r2 + 2 * u * u)
    vd = v * c + 2 * p[1] * u * v + p[0] * (r2 + 2 * v * v)
    px = np.column_stack([fx * ud + cx, fy * vd + cy])
    cam = opencv_camera(fx, fy, k, p, s, "cameras.txt")
    measured = np.column_stack([(px[:, 0] - cx) * s, -(px[:, 1] - cy) * s])
    f = fy * s
    assert cam.focal_length == f and cam.affinity == (fx / fy - 1, 0.0)
    assert np.abs(cam.correct(measured) - np.column_stack([f * u, -f * v])).max() < 1e-10


def test_camera_files_of_before_stay_valid():
    """focal_length, principal_point, radial, sd, pixel_size as before: no decentering, no
    affinity, the same reduction as the radial-only formula x = d / (1 + k1 r^2 + ...)."""
    old = {"focal_length": 152.0, "principal_point": [0.01, -0.02], "radial": [5e-9, 1e-13],
           "sd": 0.003, "pixel_size": 0.01}
    cam = camera_from_mapping(old, "camera.yaml")
    assert cam.decentering == (0.0, 0.0) and cam.affinity == (0.0, 0.0)
    assert cam.radial == (5e-9, 1e-13, 0.0) and cam.sd == 0.003
    true = np.random.default_rng(1).uniform(-110, 110, (50, 2))
    r2 = (true * true).sum(axis=1, keepdims=True)
    measured = true * (1 + 5e-9 * r2 + 1e-13 * r2 ** 2) + [0.01, -0.02]
    assert np.abs(cam.correct(measured) - true).max() < 1e-12
    assert "decentering" not in cam.summary() and "affinity" not in cam.summary()
    new = camera_from_mapping(old | {"decentering": [1e-6], "affinity": [1e-4, 2e-5]}, "c")
    assert new.decentering == (1e-6, 0.0) and new.affinity == (1e-4, 2e-5)
    for bad in ({"decentering": [0.5, 0]}, {"affinity": [0.3]}, {"decentering": [1, 2, 3]}):
        with pytest.raises(InputError, match=r"c: (decentering|affinity)"):
            camera_from_mapping(old | bad, "c")


def test_several_cameras_reduce_to_the_reference_camera_constant():
    a = InteriorOrientation("a", 152.0, radial=(-4e-9, 0.0, 0.0), sd=0.003)
    b = InteriorOrientation("b", 120.0, affinity=(1e-4, 0.0), sd=0.002)
    cams = block_cameras({"A": a, "B": b}, {"p1": "A", "p2": "B", "p3": "A"})
    assert isinstance(cams, PhotoCameras) and cams.reference == "A" and cams.focal_length == 152.0
    true = np.array([[10.0, 20.0], [-30.0, 5.0], [50.0, -60.0]])
    at_own = true * np.array([[1.0], [120.0 / 152.0], [1.0]])  # photo p2 at its own f
    measured = np.vstack([_forward(at_own[[0]], k=(-4e-9, 0, 0)),
                          _forward(at_own[[1]], b=(1e-4, 0.0)),
                          _forward(at_own[[2]], k=(-4e-9, 0, 0))])
    xy, scale = cams.reduce(np.array(["p1", "p2", "p3"]), measured)
    assert np.abs(xy - true).max() < 1e-12 and scale.tolist() == [1.0, 152.0 / 120.0, 1.0]
    assert cams.default_sd(np.array(["p2", "p1"])).tolist() == [0.002, 0.003]
    assert block_cameras({"A": a, "B": b}, {"p1": "A"}) is a  # one camera used: itself
    assert "camera A (2 photos)" in cams.summary() and "use it as camera.focal_length" in cams.summary()


def test_camera_keys_per_camera():
    keys = camera_keys({"pixel_size": 0.01, "sd": 0.003,
                        "cameras": {2: {"pixel_size": 0.008}, "3": None}}, "c.yaml", ["1", "2", "3"])
    assert keys == {"1": {"pixel_size": 0.01, "sd": 0.003}, "2": {"pixel_size": 0.008, "sd": 0.003},
                    "3": {"pixel_size": 0.01, "sd": 0.003}}
    with pytest.raises(InputError, match=r"c.yaml: cameras must map each camera id"):
        camera_keys({"cameras": [1, 2]}, "c.yaml", ["1"])
    with pytest.raises(InputError, match=r"c.yaml: cameras.2: sd must lie"):
        camera_keys({"cameras": {2: {"sd": 5.0}}}, "c.yaml", ["1", "2"])


def test_strips_from_capture_times():
    """The exposure order of the times (the ids say nothing: shuffled), a new strip at each
    turn (a pause of 90 s; the positions alone do not split lines flown on in one line)."""
    names = [f"IMG_{n}" for n in np.random.default_rng(4).permutation(12) + 1]
    pos = {names[i]: np.array([i * 920.0, 0.0, 1500.0]) for i in range(12)}
    times = {names[i]: 2.0 * i + 90.0 * (i // 4) for i in range(12)}
    strips = inputs.strips_from_positions(pos, "c", times=times)
    assert [p for _, p in strips] == [tuple(names[0:4]), tuple(names[4:8]), tuple(names[8:12])]
    in_order = {f"IMG_{i + 1}": pos[names[i]] for i in range(12)}
    assert len(inputs.strips_from_positions(in_order, "c")) == 1  # without times: one line
    partial = {f"IMG_{i + 1}": t for i, t in enumerate(list(times.values())[:5])}
    assert len(inputs.strips_from_positions(in_order, "c", times=partial)) == 1  # some: unused
