"""The documentation stands on its own: docs/config.md is generated from postcal/config.py and
must match it, and no document points outside the repository."""

from __future__ import annotations

import dataclasses
import importlib.util
import re
from pathlib import Path

import yaml

from postcal.config import Config, config_from_mapping

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"


def _generator():
    spec = importlib.util.spec_from_file_location("gen_config", DOCS / "gen_config.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_config_md_is_generated_from_the_dataclasses():
    expected = _generator().render()
    current = (DOCS / "config.md").read_text(encoding="utf-8")
    assert current == expected, "docs/config.md is out of date: run python docs/gen_config.py"


def test_config_md_lists_every_key_with_a_comment():
    text = _generator().render()
    for sec in dataclasses.fields(Config):
        for f in dataclasses.fields(getattr(Config(), sec.name)):
            row = next((line for line in text.splitlines() if line.startswith(f"| `{sec.name}.{f.name}` ")),
                       None)
            assert row is not None, f"{sec.name}.{f.name} missing from docs/config.md"
            assert "(no comment in postcal/config.py)" not in row, f"{sec.name}.{f.name} has no comment"


def test_the_defaults_block_reads_back_as_the_defaults():
    text = _generator().render()
    block = text.split("```yaml")[-1].split("```")[0]
    assert config_from_mapping(yaml.safe_load(block)) == Config()


def test_field_comments_above_and_trailing_are_both_found():
    docs = _generator()._field_docs(
        "class A:\n"
        "    # first line\n"
        "    # second line\n"
        "    x: int = 1\n"
        "    y: int = 2  # trailing\n"
        "\n"
        "    # not attached: a blank line follows\n"
        "\n"
        "    z: int = 3\n")
    assert docs["A"] == {"x": "first line second line", "y": "trailing", "z": ""}


def test_no_reference_outside_the_repository():
    files = [ROOT / "README.md", *DOCS.rglob("*.md"), *(ROOT / "postcal").rglob("*.py")]
    bad = []
    for path in files:
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if re.search(r"model\.md|\.\./shared|shared/docs|shared/seeds", line):
                bad.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not bad, "references outside the repository:\n" + "\n".join(bad)


def test_install_hints_work_for_a_clone():
    """`pip install 'postcal[...]'` cannot work while postcal is not on an index: the docs and the
    messages say `pip install -e '.[...]'` (README: once, saying when the other would work)."""
    bad = []
    for path in [ROOT / "README.md", *DOCS.rglob("*.md"), *(ROOT / "postcal").rglob("*.py")]:
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if re.search(r"pip install '?postcal\[", line) and "works only once" not in line:
                bad.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not bad, "install hints that do not work from a clone:\n" + "\n".join(bad)


def test_relative_links_of_the_docs_resolve():
    bad = []
    for path in [ROOT / "README.md", *DOCS.rglob("*.md")]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+://", target):
                continue
            if not (path.parent / target).exists():
                bad.append(f"{path.relative_to(ROOT)}: {target}")
    assert not bad, "links to missing files:\n" + "\n".join(bad)


def test_each_section_of_the_method_names_the_modules_that_implement_it():
    """docs/method.md: every numbered section of the method (1 to 9) says in which modules it is
    computed, and those modules exist."""
    text = (DOCS / "method.md").read_text(encoding="utf-8")
    sections = re.split(r"^## ", text, flags=re.M)[1:]
    numbered = {s.split(".", 1)[0]: s for s in sections if s[:1].isdigit()}
    assert sorted(numbered, key=int)[:9] == [str(i) for i in range(1, 10)]
    for number in map(str, range(1, 10)):
        body = numbered[number]
        found = re.findall(r"Implemented in ((?:`[^`]+`,?\s*)+)\.", body)
        assert found, f"section {number} of docs/method.md names no module (Implemented in ...)"
        for block in found:
            for path in re.findall(r"`([^`]+)`", block):
                assert (ROOT / path).is_file(), f"section {number}: {path} does not exist"


def test_every_file_the_documents_name_exists():
    """A path of the repository named in README.md or docs/ (tests/..., postcal/..., bench/...,
    samples/...) is a file that exists: the documents move with the code."""
    pattern = re.compile(r"\b((?:tests|postcal|bench|samples)/[\w/.-]+\.(?:py|csv|yaml|json))\b")
    missing = []
    for doc in [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]:
        for path in pattern.findall(doc.read_text(encoding="utf-8")):
            if not (ROOT / path).exists():
                missing.append(f"{doc.name}: {path}")
    assert not missing, "\n".join(missing)
