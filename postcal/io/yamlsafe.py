"""A strict YAML loader for configuration files (postcal.yaml, sim.yaml, camera files).

PyYAML's ``safe_load`` is safe against code execution but not against a small file that expands
to gigabytes through aliases ("billion laughs"), it reads ``1e-8`` as a string (YAML 1.1 needs a
dot), and a repeated key silently replaces the first.  :func:`load_yaml` refuses anchors and
aliases (a configuration never needs them), reads numbers as YAML 1.2 does (``010`` is ten,
not YAML 1.1's octal eight; ``0o10`` and ``0x10`` are octal and hexadecimal, ``1_000`` and
``1:30`` are text), rejects duplicate keys and control characters, and names the file and line
in every message.
"""

from __future__ import annotations

import os
import re
from collections.abc import Hashable
from pathlib import Path
from typing import Any

import yaml
from yaml.constructor import ConstructorError
from yaml.events import AliasEvent

from ..errors import InputError, printable
from .inputcheck import not_a_file

MAX_BYTES = 1 << 20  # a configuration is a few hundred bytes; refuse to parse megabytes

# YAML 1.2 core schema floats: the exponent needs no dot ("1e-8"), as in every other language
_FLOAT_12 = re.compile(r"""^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?
                          |[-+]?\.(?:inf|Inf|INF)
                          |\.(?:nan|NaN|NAN))$""", re.X)
# YAML 1.2 core schema integers: decimal (a leading zero is still decimal), 0o octal, 0x hex
_INT_12 = re.compile(r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$")
# what YAML allows in a stream (1.2, 5.1): tab, LF, CR and the printable characters
_NOT_PRINTABLE = re.compile("[^\x09\x0a\x0d\x20-\x7e\x85\xa0-\ud7ff\ue000-\ufffd"
                            "\U00010000-\U0010ffff]")
_LABELS: dict[str, str] = {}  # a temporary copy of stdin -> the name messages give it


class StrictLoader(yaml.SafeLoader):
    """SafeLoader without anchors or aliases, with YAML 1.2 floats and unique keys."""

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()  # type: ignore[no-untyped-call]  # unannotated in types-PyYAML
        if isinstance(event, AliasEvent) or getattr(event, "anchor", None) is not None:
            raise ConstructorError(None, None, "anchors and aliases (& and *) are not allowed in a "
                                   "postcal file; write the values out", event.start_mark)
        return super().compose_node(parent, index)

    def construct_mapping(self, node: Any, deep: bool = False) -> dict[Hashable, Any]:
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, Any] = {}
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                try:
                    hash(key)
                except TypeError:
                    raise ConstructorError(None, None, "a key must be a plain value",
                                           key_node.start_mark) from None
                if key in seen:
                    raise ConstructorError(
                        None, None, f"duplicate key {key!r} (first on line {seen[key].line + 1}); "
                        "give each key once", key_node.start_mark)
                seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)

    def construct_yaml_int(self, node: Any) -> int:
        """An integer as YAML 1.2 reads it (the resolver lets through only :data:`_INT_12`)."""
        text = str(self.construct_scalar(node))
        if text.startswith(("0o", "0x")):
            return int(text[2:], 8 if text[1] == "o" else 16)
        return int(text, 10)


# the int and float resolvers of YAML 1.1 replaced by those of YAML 1.2 (ints tried first)
_NUMBERS = ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float")
StrictLoader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag not in _NUMBERS]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
StrictLoader.add_implicit_resolver("tag:yaml.org,2002:int", _INT_12, list("-+0123456789"))
StrictLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_12, list("-+0123456789."))
StrictLoader.add_constructor("tag:yaml.org,2002:int", StrictLoader.construct_yaml_int)


def label(path: str | os.PathLike[str], name: str) -> None:
    """Messages about the file ``path`` (a temporary copy of stdin) name it ``name``."""
    _LABELS[str(path)] = name


def source_name(path: str | os.PathLike[str]) -> str:
    """The name of a file in messages: its path, or the label given with :func:`label`."""
    return _LABELS.get(str(path), printable(str(path)))


def loads(text: str, source: str) -> Any:
    """Parse YAML text; every problem is an InputError naming ``source`` and the line."""
    bad = _NOT_PRINTABLE.search(text)
    if bad:  # PyYAML's reader refuses them too, without the line
        line = text.count("\n", 0, bad.start()) + 1
        column = bad.start() - (text.rfind("\n", 0, bad.start()) + 1) + 1
        raise InputError(f"{source}: line {line}, column {column}: control character "
                         f"{ord(bad.group()):#04x}; YAML allows none (not even in a comment): "
                         "remove it")
    try:
        loader = StrictLoader(text)
    except yaml.YAMLError as exc:
        raise InputError(f"{source}: not valid YAML: {exc}") from None
    loader.name = source  # marks say the file, not "<unicode string>"
    try:
        return loader.get_single_data()
    except yaml.YAMLError as exc:
        raise InputError(f"{source}: not valid YAML: {exc}") from None
    except RecursionError:
        raise InputError(f"{source}: the YAML is nested too deeply to be a postcal file") from None
    finally:
        loader.dispose()


def load_yaml(path: str | os.PathLike[str]) -> Any:
    """The content of a YAML file; InputError if it is missing, too large, not UTF-8 or not YAML."""
    p = Path(path)
    if not p.is_file():
        raise InputError(not_a_file(p))
    name = source_name(p)
    with open(p, "rb") as handle:
        data = handle.read(MAX_BYTES + 1)
    if len(data) > MAX_BYTES:
        raise InputError(f"{name}: larger than {MAX_BYTES // 1024} KiB; this is not a postcal "
                         "configuration file")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"{name}: not UTF-8 text (byte {data[exc.start]:#04x} at offset "
                         f"{exc.start}); save the file as UTF-8") from None
    if "\x00" in text:
        raise InputError(f"{name}: holds NUL bytes; this is not a YAML text file")
    return loads(text, name)


__all__ = ["StrictLoader", "label", "load_yaml", "loads", "source_name"]
