"""Import structure: ``import postcal`` and ``postcal --help`` stay light (modules checked in a
fresh interpreter; the times are in make bench), the lazy exports and commands are complete, and
the BLAS thread setting."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import click
import pytest

import postcal
from postcal import threads
from postcal.cli import COMMANDS, main

HEAVY = ("scipy.stats", "matplotlib", "pandas", "dask")


def loaded_after(code: str) -> set[str]:
    """Top-level and dotted module names present after running ``code`` in a new interpreter."""
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys, json\n"
                          "print(json.dumps(sorted(sys.modules)))"],
                         check=True, capture_output=True, text=True).stdout
    return set(json.loads(out.strip().splitlines()[-1]))


def test_import_postcal_loads_no_heavy_module():
    mods = loaded_after("import postcal")
    for heavy in HEAVY:
        assert heavy not in mods, heavy
    assert "numpy" not in mods and "scipy" not in mods


def test_help_loads_no_numpy_consumer():
    code = ("import sys\nsys.argv = ['postcal', '--help']\nfrom postcal.cli import main\n"
            "try:\n    main()\nexcept SystemExit:\n    pass\n")
    mods = loaded_after(code)
    for heavy in (*HEAVY, "numpy", "scipy", "yaml", "pyarrow", "postcal.fit.solve",
                  "postcal.io.block"):
        assert heavy not in mods, heavy


def test_lazy_exports_resolve_to_the_defining_modules():
    assert sorted(postcal.__all__) == sorted(postcal._EXPORTS)
    for name in postcal.__all__:
        obj = getattr(postcal, name)
        assert obj.__module__ == f"postcal.{postcal._EXPORTS[name]}", name
    assert set(postcal.__all__) <= set(dir(postcal))
    with pytest.raises(AttributeError):
        postcal.no_such_name  # noqa: B018


def test_lazy_commands_are_the_real_ones():
    ctx = click.Context(main)
    for name in COMMANDS:
        cmd = main.get_command(ctx, name)
        assert isinstance(cmd, click.Command) and cmd.name == name
    assert main.get_command(ctx, "nope") is None


def test_threads_setting(monkeypatch):
    monkeypatch.delenv(threads.ENV, raising=False)
    assert threads.requested() == 1
    monkeypatch.setenv(threads.ENV, "3")
    assert threads.requested() == 3
    assert threads.requested("auto") == 0 and threads.requested(2) == 2
    for bad in ("x", -1):
        with pytest.raises(ValueError):
            threads.requested(bad)


def test_blas_threads_limits_the_pool():
    threadpoolctl = pytest.importorskip("threadpoolctl")
    import numpy  # noqa: F401  (loads the BLAS library)

    with threads.blas_threads(1) as n:
        assert n == 1
        info = threadpoolctl.threadpool_info()
        assert info and all(p["num_threads"] == 1 for p in info if p["user_api"] == "blas")


def test_cli_threads_option():
    from click.testing import CliRunner

    r = CliRunner().invoke(main, ["--threads", "x", "solve", "--help"])
    assert r.exit_code == 2 and "threads" in r.output
    r = CliRunner().invoke(main, ["--threads", "2", "solve", "--help"])
    assert r.exit_code == 0, r.output


def test_results_do_not_depend_on_the_thread_count(tmp_path):
    """The same report with 1 and 2 BLAS threads (the default 1 is not a different answer), to the
    promise of docs/validation.md ("BLAS threads": report numbers to 1e-6 relative): a blocked
    kernel may sum in another order, so exact agreement depends on the machine."""
    from pathlib import Path

    from click.testing import CliRunner

    sample = Path(__file__).resolve().parents[2] / "samples" / "block"
    reports = []
    for n in ("1", "2"):
        out = tmp_path / f"report{n}.json"
        r = CliRunner().invoke(main, ["--threads", n, "solve", str(sample / "block.csv"), "--method",
                                      "direct", "--config", str(sample / "postcal.yaml"),
                                      "--report", str(out), "-q"])
        assert r.exit_code == 0, r.output
        reports.append(json.loads(out.read_text()))
    a, b = (r["block"]["parameters"] for r in reports)
    assert list(a) == list(b)
    estimated = [name for name in a if a[name]["value"] is not None]
    assert estimated
    for name in estimated:
        assert a[name]["value"] == pytest.approx(b[name]["value"], rel=1e-6, abs=1e-15), name
        assert a[name]["sigma"] == pytest.approx(b[name]["sigma"], rel=1e-6), name
    assert reports[0]["block"]["sigma0"] == pytest.approx(reports[1]["block"]["sigma0"], rel=1e-6)


@pytest.mark.parametrize(("env", "expected"), [(None, 1), ("2", 2)])
def test_every_blas_library_of_a_command_runs_the_requested_threads(env, expected):
    """In a fresh process, as `postcal solve` runs: numpy's and scipy's OpenBLAS both limited."""
    pytest.importorskip("threadpoolctl")
    import os
    from pathlib import Path

    sample = Path(__file__).resolve().parents[2] / "samples" / "block"
    code = ("import sys\nimport postcal.fit.solve as p\nreal = p.solve\n"
            "def spy(*a, **k):\n    from threadpoolctl import threadpool_info\n"
            "    print('THREADS', sorted({i['num_threads'] for i in threadpool_info()"
            " if i['user_api'] == 'blas'}), file=sys.stderr)\n    return real(*a, **k)\n"
            "p.solve = spy\nfrom postcal.cli import main\n"
            "main()\n")
    environ = {k: v for k, v in os.environ.items()
               if k not in ("POSTCAL_THREADS", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    if env is not None:
        environ["POSTCAL_THREADS"] = env
    r = subprocess.run([sys.executable, "-c", code, "solve", str(sample / "block.csv"), "--method",
                        "direct", "--config", str(sample / "postcal.yaml"), "-q"],
                       capture_output=True, text=True, env=environ)
    assert r.returncode == 0, r.stderr
    line = [x for x in r.stderr.splitlines() if x.startswith("THREADS")][0]
    assert line == f"THREADS [{expected}]"


def test_the_core_does_no_io():
    """postcal.core (the domain types and their math) loads neither pandas, pyarrow nor yaml,
    nor the reading and writing modules."""
    mods = loaded_after("import postcal.core.block, postcal.core.rotations, postcal.core.parameters, "
                        "postcal.core.geometry, postcal.core.design, postcal.stats.snooping, "
                        "postcal.stats.congruency, postcal.stats.estimability")
    for io_module in ("pandas", "pyarrow", "yaml", "postcal.io.block", "postcal.io.control", "postcal.io.tables",
                      "postcal.io.text", "postcal.io.writers", "postcal.io.outputs", "postcal.io.atomic",
                      "postcal.io.configfile", "postcal.io.yamlsafe"):
        assert io_module not in mods, io_module


def _numbers_of(text: str) -> list[tuple[str, float, float]]:
    """Every number of a written file with the tolerance of its writing: (token, value, one unit
    of the last digit written, or 0 for a number written in full precision)."""
    out = []
    for tok in re.findall(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?", text):
        mant, _, exp = tok.lower().partition("e")
        places = len(mant.partition(".")[2]) - (int(exp) if exp else 0)
        # 12 or more significant digits: repr() of a float, not rounded for the reader
        digits = len(mant.replace("-", "").replace(".", "").lstrip("0"))
        out.append((tok, float(tok), 0.0 if digits >= 12 else 10.0 ** -places))
    return out


def equal_numbers(one: bytes, two: bytes, rel: float, floor: float = 0.0) -> list[str]:
    """Where two written files differ by more than ``rel`` relative (or ``floor`` absolute), or
    by more than a flip of the last written digit (a value on a rounding boundary), or in their
    text."""
    a, b = one.decode(), two.decode()
    pattern = r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?"
    if re.sub(pattern, "#", a) != re.sub(pattern, "#", b):
        return ["the text around the numbers differs"]
    bad = []
    for (ta, va, ua), (tb, vb, ub) in zip(_numbers_of(a), _numbers_of(b)):
        if abs(va - vb) > rel * max(abs(va), abs(vb)) + 1.01 * max(ua, ub) + floor:
            bad.append(f"{ta} against {tb}")
    return bad


def test_the_thread_comparison_can_fail():
    """A difference of 1e-8 relative in a full-precision number, or of ten units of the last
    written digit of a coordinate, is found; a flip of the last digit is allowed; the floor is
    absolute."""
    base = b"x,y\n452311.1234,0.12345678901234567\n"
    assert equal_numbers(base, base, 1e-9) == []
    assert equal_numbers(base, b"x,y\n452311.1235,0.12345678901234567\n", 1e-9) == []
    assert equal_numbers(base, b"x,y\n452311.1244,0.12345678901234567\n", 1e-9)
    assert equal_numbers(base, b"x,y\n452311.1234,0.12345679901234567\n", 1e-9)
    assert equal_numbers(base, b"x,z\n452311.1234,0.12345678901234567\n", 1e-9)
    assert equal_numbers(base, b"x,y\n452311.1234,0.12345678911234567\n", 1e-9, 1e-10) == []
    assert equal_numbers(base, b"x,y\n452311.1234,0.12345679001234567\n", 1e-9, 1e-10)
