"""Figures and the HTML page of postcal report, drawn from the JSON report alone.

Every figure is rendered at 4 strips (samples/block), 50 and 200 strips (simulated), and checked
for what makes it readable: labelled axes with units, a title inside the figure, integer ticks
on count axes, at most 25 strip labels, arrow keys, and contrast of the numbers on the
correlation cells.
"""

from __future__ import annotations

import functools
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

import postcal
import postcal.io.block  # postcal.io.block.block_from_table below (postcal loads it lazily)
from postcal.cli import main
from postcal.report.figure_data import report_figures
from postcal.report.figures import png_size
from postcal.simulation import BlockSpec, simulate_block

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
pytest.importorskip("matplotlib")
UNIT = re.compile(r"\((mm|m|um|mgon|count|dimensionless)[),;]|\b(mm|mgon|um)\b")


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def direct(tmp_path_factory):
    d = tmp_path_factory.mktemp("direct")
    r = run("solve", SAMPLES / "block" / "block.csv", "--method", "direct",
        "--config", SAMPLES / "block" / "postcal.yaml",
            "--report", d / "report.json", "--plots", d / "plots")
    assert r.exit_code == 0, r.output
    return d


@functools.cache
def solved_block(strips: int):
    """The block of the figures' report of ``strips`` strips and its direct solve (4: samples/block)."""
    import warnings

    if strips == 4:
        block = postcal.read_block(SAMPLES / "block" / "block.csv")
        cfg = postcal.read_config(SAMPLES / "block" / "postcal.yaml")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return block, postcal.solve(block, cfg, method="direct")
    spec = BlockSpec(strips=strips, photos=8, relief=20.0, noise=3.0, seed=strips,
                     params={"phi1": 3e-4, "kappa1": -2e-4, "phi2": 1.5e-4, "omega2": 2.5e-4,
                             "kappa2": -1.8e-4, "pa1": 8.0, "pa2": -5.0, "pa3": 8.0})
    table, _ = simulate_block(spec)
    block = postcal.io.block.block_from_table(table.astype({c: str for c in ("strip", "model", "point")}),
                                             f"sim{strips}/block.csv")
    cfg = postcal.config_from_mapping({
        "camera": {"focal_length": spec.focal_length},
        "p_field": {"rows": spec.rows, "x_node": spec.x_node, "y_node": spec.y_node},
        "model": {"sd_xy": 0.014, "sd_z": 0.021}})
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return block, postcal.solve(block, cfg, method="direct")


def simulated_report(strips: int) -> dict:
    block, res = solved_block(strips)
    report = res.to_dict(report_figures(block, res))  # the figure data built after the fit
    return json.loads(json.dumps(report))  # what report.json holds


def with_points(report: dict, n: int, seed: int = 0) -> dict:
    """The report with an ``adjustment`` section of n check points and n // 4 control points
    spread over the block (what the rigorous method writes)."""
    rng = np.random.default_rng(seed)
    p = report["figures"]["pairs"]
    x, y = np.asarray(p["x"]), np.asarray(p["y"])
    idx = rng.choice(x.size, size=n + n // 4, replace=x.size < n + n // 4)

    def side(scale: float, names: list[str]) -> dict:
        return {k: (rng.normal(0, scale, 3)).tolist() for k in names}

    check = [f"C{i}" for i in range(n)]
    ctrl = [f"G{i}" for i in range(n // 4)]
    pos = {k: [float(x[i]), float(y[i])] for k, i in zip(check + ctrl, idx)}

    def adj(scale: float) -> dict:
        return {"check_points": {"errors": side(scale, check), "rmse": None, "count": n},
                "control_residuals": side(scale / 3, ctrl), "positions": pos}

    out = dict(report)
    out["adjustment"] = {"before": adj(0.3), "after": adj(0.05)}
    return out


@pytest.fixture(scope="module")
def reports(direct) -> dict[int, dict]:
    four = json.loads((direct / "report.json").read_text())
    return {4: with_points(four, 60), 50: with_points(simulated_report(50), 200),
            200: with_points(simulated_report(200), 500)}


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    import matplotlib.pyplot as plt

    plt.close("all")


def _canvas(fig):
    fig.canvas.draw()
    return fig.canvas.get_renderer()


def _check_readable(fig, what: str) -> None:
    """Every axes with data has x and y labels with a unit; every text is inside the figure and
    at least 6 pt; at most 25 labelled ticks on an axis."""
    renderer = _canvas(fig)
    W, H = fig.bbox.width, fig.bbox.height
    for ax in fig.axes:
        if not ax.axison:
            continue
        is_colourbar = ax.get_label() == "<colorbar>" or hasattr(ax, "_colorbar")
        labels = [ax.get_xlabel(), ax.get_ylabel()]
        if is_colourbar:
            assert any(UNIT.search(t) for t in labels if t), (what, "colour bar without a unit", labels)
            continue
        assert ax.get_xlabel() and ax.get_ylabel(), (what, "unlabelled axis", labels)
        for label in labels:  # a unit, or a categorical axis (strips, parameters) said so
            assert UNIT.search(label) or label.split()[0] in ("strip", "parameter"), (what, labels)
        for axis in (ax.xaxis, ax.yaxis):
            shown = [t for t in axis.get_ticklabels() if t.get_text()]
            assert len(shown) <= 25, (what, "too many tick labels", len(shown))
            assert all(t.get_fontsize() >= 6 for t in shown), what
    texts = list(fig.texts)
    for ax in fig.axes:
        texts += [ax.title, ax._left_title, ax._right_title, ax.xaxis.label, ax.yaxis.label, *ax.texts]
        if ax.get_legend():
            texts += ax.get_legend().get_texts()
        for axis, (lo, hi) in ((ax.xaxis, ax.get_xlim()), (ax.yaxis, ax.get_ylim())):
            lo, hi = min(lo, hi), max(lo, hi)
            texts += [t.label1 for t in axis.get_major_ticks()
                      if lo - 1e-9 * abs(hi - lo) <= t.get_loc() <= hi + 1e-9 * abs(hi - lo)]
    for leg in fig.legends:
        texts += leg.get_texts()
    texts = [t for t in texts if t.get_visible() and t.get_text().strip()]
    for t in texts:
        box = t.get_window_extent(renderer)
        assert box.x0 >= -1 and box.y0 >= -1 and box.x1 <= W + 1 and box.y1 <= H + 1, \
            (what, "text outside the figure", t.get_text()[:60])


def _count_axes_are_integer(fig, what: str) -> None:
    _canvas(fig)
    for ax in fig.axes:
        if "count" in ax.get_ylabel():
            ticks = ax.get_yticks()
            assert np.allclose(ticks, np.round(ticks)), (what, ticks)


@pytest.mark.parametrize("strips", [4, 50, 200])
def test_histograms_readable_with_integer_counts(reports, strips):
    from postcal.report.plots import histograms

    fig, data = histograms(reports[strips])
    _check_readable(fig, f"histograms {strips}")
    _count_axes_are_integer(fig, "histograms")
    assert all(c["before"] == data["triplets"] for c in data["counts"].values())
    strip = next(iter(reports[strips]["strips"]))
    fig, d = histograms(reports[strips], strip)
    _check_readable(fig, "histograms strip")
    _count_axes_are_integer(fig, "histograms strip")
    assert 0 < d["triplets"] < data["triplets"] or strips == 1


@pytest.mark.parametrize("strips", [4, 50, 200])
def test_vectors_before_and_after_share_one_scale(reports, strips):
    """One arrow scale and one colour range for before and after (compared by eye; they had
    100 and 90 mm keys): the 90th percentile of the planimetric discrepancies of both, the 98th
    of |DZ|, computed here from the report's pairs; the before arrows of a readable length, the
    after arrows shorter by what the correction removed."""
    from postcal.report.figure_data import MAX_ARROWS
    from postcal.report.plots import vectors

    p = reports[strips]["figures"]["pairs"]
    both = 1000 * np.vstack([np.asarray(p[w], dtype=float).reshape(-1, 3) for w in ("before", "after")])
    key = float(f"{np.percentile(np.hypot(both[:, 0], both[:, 1]), 90):.1g}")
    zlim = float(np.percentile(np.abs(both[:, 2]), 98))
    figs = {w: vectors(reports[strips], w) for w in ("before", "after")}
    scales = set()
    for w, (fig, data) in figs.items():
        _check_readable(fig, f"vectors {w} {strips}")
        assert data["drawn"] <= MAX_ARROWS
        assert data["scale_mm"] == key and data["dz_limit_mm"] == pytest.approx(zlim)
        quiver = [c for c in fig.axes[0].collections if hasattr(c, "U")][0]
        scales.add(quiver.scale)
        assert quiver.get_clim() == pytest.approx((-zlim, zlim))
    assert len(scales) == 1
    quiver = [c for c in figs["before"][0].axes[0].collections if hasattr(c, "U")][0]
    length = np.hypot(quiver.U, quiver.V) / quiver.scale  # inches on paper
    assert 0.15 < np.percentile(length, 90) < 0.5, "before: arrows not of a readable length"
    after = [c for c in figs["after"][0].axes[0].collections if hasattr(c, "U")][0]
    assert np.percentile(np.hypot(after.U, after.V), 90) < np.percentile(np.hypot(quiver.U, quiver.V), 90)


@pytest.mark.parametrize("strips", [4, 50])
def test_every_histogram_panel_gives_the_rms_before_and_after(reports, strips):
    """The RMS of each junction quantity before and after, block-wide and per strip, computed
    here from the solve's junction values, in the legend of every panel."""
    from postcal.report.figure_data import JUNCTION_QUANTITIES, figure_data
    from postcal.report.plots import histograms

    block, res = solved_block(strips)
    j = figure_data(block, res)["junctions"]
    fig, data = histograms(reports[strips])
    for ax, q in zip(fig.axes, JUNCTION_QUANTITIES):
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        for w in ("before", "after"):
            rms = 1000 * np.sqrt(np.mean(np.asarray(j[w][q]) ** 2))
            assert f"{w}, RMS {rms:.1f} mm" in labels, (q, w, labels, rms)
            assert data["counts"][q]["rms_mm"][w] == f"{rms:.1f} mm"
    strip = str(block.strip_ids[0])
    fig, data = histograms(reports[strips], strip)
    sel = np.asarray(j["strip"]) == strip
    for q in JUNCTION_QUANTITIES:
        rms = 1000 * np.sqrt(np.mean(np.asarray(j["after"][q])[sel] ** 2))
        assert data["counts"][q]["rms_mm"]["after"] == f"{rms:.1f} mm"


def test_the_similarity_removed_is_the_best_fitting_one():
    """A pure similarity (shift, small rotation, scale) leaves nothing; the rest of any field is
    orthogonal to every similarity (the normal equations of the 7 unknowns, built here by
    finite differences of an exact similarity, are satisfied)."""
    from postcal.report.figure_data import remove_similarity

    X, Y = np.meshgrid(np.linspace(-90, 1010, 9), np.linspace(-700, 700, 7))
    h = -1500.0
    q = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, h)])
    c = q - q.mean(axis=0)
    w, t, lam = np.array([2e-5, -3e-5, 1e-5]), np.array([4.0, -2.0, 7.0]), 3e-5
    d = 1000 * (t / 1000 + np.cross(w, c) + lam * c)  # mm
    rest, p = remove_similarity(X, Y, h, d)
    assert np.abs(rest).max() < 1e-9 * np.abs(d).max()
    rng = np.random.default_rng(1)
    field = rng.normal(size=d.shape) * 100 + d
    rest, _ = remove_similarity(X, Y, h, field)
    for k in range(7):  # each similarity direction, as a field of its own
        e = np.zeros(7)
        e[k] = 1.0
        s = np.column_stack([np.full(X.size, e[0]), np.full(X.size, e[1]), np.full(X.size, e[2])]) \
            + np.cross(e[3:6], c) + e[6] * c
        assert abs((rest * s).sum()) < 1e-8 * np.abs(rest).sum() * np.abs(s).max()


@pytest.mark.parametrize("strips", [4, 50, 200])
def test_parameters_readable_at_many_strips(reports, strips):
    from postcal.report.plots import parameters

    fig, data = parameters(reports[strips])
    _check_readable(fig, f"parameters {strips}")
    assert data["parameters"]


def test_parameters_say_when_the_strip_set_differs(reports):
    from postcal.report.plots import parameters

    report = json.loads(json.dumps(reports[4]))
    blk = report["block"]["parameters"]
    strip = next(iter(report["strips"].values()))["parameters"]
    strip["pa13x"] = dict(blk["phi1"], unit="um")  # a parameter only the strips estimate
    fig, data = parameters(report)
    titles = [ax.get_title() for ax in fig.axes]
    assert any("strip set only" in t for t in titles), titles
    assert data["other_set"] >= 1


@pytest.mark.parametrize("strips", [4, 200])
def test_correlation_numbers_contrast_with_their_cells(reports, strips):
    from matplotlib.colors import to_rgb

    from postcal.report.plots import correlations

    fig, data = correlations(reports[strips])
    _check_readable(fig, "correlations")
    ax = fig.axes[0]
    im = ax.images[0]

    def lum(c):
        r, g, b = to_rgb(c)
        return 0.2126 * r + 0.7152 * g + 0.0722 * b

    for t in ax.texts:
        x, y = t.get_position()
        cell = im.cmap(im.norm(im.get_array()[int(round(y)), int(round(x))]))
        a, b = sorted((lum(cell), lum(t.get_color())))
        assert (b + 0.05) / (a + 0.05) >= 3.0, (t.get_text(), cell, t.get_color())


@pytest.mark.parametrize("strips", [4, 50, 200])
def test_deformation_readable(reports, strips):
    """Two panels: as estimated, and less each model's best-fitting similarity (what survives
    the adjustment): smaller, each with its RMS."""
    from postcal.report.plots import deformation

    fig, data = deformation(reports[strips])
    _check_readable(fig, "deformation")
    assert data["max_dxy_mm"] > 0
    panels = [ax for ax in fig.axes if ax.get_xlabel().startswith("model X")]
    assert len(panels) == 2
    assert "what survives" in panels[1].get_title() and "RMS dZ" in panels[1].get_title()
    assert 0 < data["survives"]["max_dz_mm"] < data["max_dz_mm"]


@pytest.mark.parametrize("strips", [4, 200])
@pytest.mark.parametrize("kind", ["check", "control"])
def test_check_point_plan_view_and_histograms(reports, strips, kind):
    from postcal.report.figure_data import MAX_ARROWS
    from postcal.report.plots import check_points

    fig, data = check_points(reports[strips], kind)
    _check_readable(fig, f"check points {kind} {strips}")
    _count_axes_are_integer(fig, "check points")
    plans = [ax for ax in fig.axes if ax.get_xlabel().startswith("X - ")]
    assert len(plans) == 2  # before and after, on the block
    for ax in plans:
        q = [c for c in ax.collections if hasattr(c, "U")][0]
        assert len(q.U) <= MAX_ARROWS
    assert data["points"] == len(reports[strips]["adjustment"]["after"]["check_points"]["errors"]
                                 if kind == "check" else
                                 reports[strips]["adjustment"]["after"]["control_residuals"])


def _overlaps(fig) -> list[tuple[str, str]]:
    """Pairs of texts of different axes that overlap on the canvas (a panel title on the x label
    or tick labels of the panel above, say)."""
    renderer = _canvas(fig)

    def texts(ax):
        ts = [ax.title, ax._left_title, ax._right_title, ax.xaxis.label]
        ts += [t for t in ax.get_xticklabels()]
        return [t for t in ts if t.get_visible() and t.get_text().strip()]

    axes = [ax for ax in fig.axes if ax.axison]
    found = []
    for i, a in enumerate(axes):
        for b in axes[i + 1:]:
            for s in texts(a):
                for t in texts(b):
                    if s.get_window_extent(renderer).overlaps(t.get_window_extent(renderer)):
                        found.append((s.get_text()[:30], t.get_text()[:30]))
    return found


def test_check_point_plan_views_do_not_overlap_when_stacked(reports):
    from postcal.report.plots import check_points

    pos = reports[4]["adjustment"]["after"]["positions"]
    xy = np.array(list(pos.values()))
    wide = {k: [float(y), float(x)] for k, (x, y) in pos.items()} if np.ptp(xy[:, 1]) > np.ptp(xy[:, 0]) else pos
    wider = json.loads(json.dumps(reports[4]))
    for side in ("before", "after"):
        wider["adjustment"][side]["positions"] = wide  # a block wider than long: stacked views
    fig, _ = check_points(wider, "check")
    assert not _overlaps(fig)


def _triplets(block_csv: Path) -> int:
    """Tie triplets counted from the block file itself: consecutive models of a strip sharing
    the three tie points of the shared photo's column."""
    t = pd.read_csv(block_csv)
    n = 0
    for _, s in t.groupby("strip", sort=False):
        models = list(dict.fromkeys(s["model"]))
        pts = {m: set(s.loc[(s["model"] == m) & (s["kind"] != "pc"), "point"]) for m in models}
        n += sum(len(pts[a] & pts[b]) == 3 for a, b in zip(models, models[1:]))
    return n


def test_histogram_counts_are_the_tie_triplets(direct):
    from postcal.report.plots import histograms

    report = json.loads((direct / "report.json").read_text())
    expected = _triplets(SAMPLES / "block" / "block.csv")
    assert expected == 40
    fig, data = histograms(report)
    for q, c in data["counts"].items():
        assert c["before"] == c["after"] == expected, q
    per_strip = sum(histograms(report, s)[1]["triplets"] for s in report["strips"])
    assert per_strip == expected


def test_report_holds_histograms_not_raw_series(direct):
    report = json.loads((direct / "report.json").read_text())
    j = report["figures"]["junctions"]
    assert j["form"] == "histograms" and "before" not in j
    assert len(report["figures"]["pairs"]["x"]) <= 5000
    assert "\n" not in (direct / "report.json").read_text().strip()  # compact encoding


def test_figure_titles_name_the_folder_of_a_block_csv(reports):
    from postcal.report.plots import block_label

    assert block_label({"source": "results/b017/block.csv"}) == "b017/block.csv"
    assert block_label({"source": "blocks/north.csv"}) == "north.csv"
    assert block_label(reports[50]) == "sim50/block.csv"


def test_vectors_draw_every_pair_and_report_rerenders(direct, tmp_path):
    report = json.loads((direct / "report.json").read_text())
    from postcal.report.plots import vectors

    _, data = vectors(report, "after")
    assert data["arrows"] == report["figures"]["pairs"]["total"] == report["block"]["tie_pairs"]
    r = run("report", direct / "report.json", "--out", tmp_path / "again")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "again" / "report.html").read_bytes() == (direct / "plots" / "report.html").read_bytes()
    r = run("report", direct / "report.json", "--out", tmp_path / "again")
    assert r.exit_code == 2 and "--force" in r.output
    assert run("report", direct / "report.json", "--out", tmp_path / "again", "--force").exit_code == 0


def test_html_has_headline_t_and_working_anchors(direct):
    page = (direct / "plots" / "report.html").read_text()
    assert "sigma0 a posteriori" in page and "global test" in page
    assert "<th>t</th>" in page and "<th>significant</th>" in page
    ids = set(re.findall(r'id="([a-z-]+)"', page))
    for target in re.findall(r'href="#([a-z-]+)"', page):
        assert target in ids, target
    assert ">1<" not in page  # 1.004 is not shown as 1 (values with the decimals of their sd)


def test_rigorous_report_has_check_point_figure(tmp_path):
    sim = tmp_path / "sim"
    assert run("simulate", "--out", sim).exit_code == 0
    r = run("solve", sim / "block.csv", "--config", sim / "postcal.yaml", "--method", "rigorous",
            "--control", sim / "control.csv", "--plots", tmp_path / "plots")
    assert r.exit_code == 0, r.output
    for name in ("check_points.png", "control_points.png"):
        assert png_size((tmp_path / "plots" / name).read_bytes()) == (1300, 800), name
    page = (tmp_path / "plots" / "report.html").read_text()
    assert "check-point RMSE before / after" in page


def test_without_matplotlib_a_clear_message_and_nothing_written(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    out = tmp_path / "corrected.csv"
    r = run("solve", SAMPLES / "block" / "block.csv", "--method", "direct",
        "--config", SAMPLES / "block" / "postcal.yaml",
            "-o", out, "--plots", tmp_path / "plots")
    assert r.exit_code == 2 and "matplotlib" in r.output and "postcal: error:" in r.output
    assert not out.exists() and not (tmp_path / "plots").exists()


def test_bad_report_file(tmp_path):
    bad = tmp_path / "r.json"
    bad.write_text('{"hello": 1}')
    r = run("report", bad, "--out", tmp_path / "o")
    assert r.exit_code == 2 and "not a report of postcal solve" in r.output


def _browser() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def test_html_page_in_headless_chromium(direct, tmp_path):
    import os

    if _browser() is None:
        if os.environ.get("POSTCAL_REQUIRE_BROWSER"):  # set by .ci/run, which installs it
            pytest.fail("Chromium is required here but not installed")
        pytest.skip("no Chromium on this machine (.ci/run installs it)")
    shot = tmp_path / "shot.png"
    subprocess.run([_browser(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                    "--no-first-run", "--disable-background-networking",
                    "--disable-component-update", "--disable-sync",
                    f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
                    "--window-size=1200,1600", (direct / "plots" / "report.html").as_uri()],
                   check=True, capture_output=True, timeout=120)
    from matplotlib.image import imread

    img = imread(shot)[..., :3]
    assert img.shape[:2] == (1600, 1200)
    dark = (img.mean(axis=2) < 0.6).mean()
    assert dark > 0.01 and img.std() > 0.05  # text, tables and figures: not a blank page


