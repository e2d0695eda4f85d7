"""A strict YAML loader for configuration files (postcal.yaml, sim.yaml, camera files).

PyYAML's ``safe_load`` is safe against code execution but not against a small file that expands
to gigabytes through aliases ("billion laughs"), it reads ``1e-8`` as a string (YAML 1.1 needs a
dot), and a repeated key silently replaces the first.  :func:`load_yaml` refuses anchors and
aliases (a configuration never needs them), reads numbers as YAML 1.2 does, rejects duplicate
keys, and names the file and line in every message.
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

from .errors import InputError

MAX_BYTES = 1 << 20  # a configuration is a few hundred bytes; refuse to parse megabytes

# YAML 1.2 core schema floats: the exponent needs no dot ("1e-8"), as in every other language
_FLOAT_12 = re.compile(r"""^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?
                          |[-+]?\.(?:inf|Inf|INF)
                          |\.(?:nan|NaN|NAN))$""", re.X)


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


# the float resolvers of YAML 1.1 replaced by the YAML 1.2 one (ints are still tried first)
StrictLoader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag != "tag:yaml.org,2002:float"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
StrictLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_12, list("-+0123456789."))


def loads(text: str, source: str) -> Any:
    """Parse YAML text; every problem is an InputError naming ``source`` and the line."""
    loader = StrictLoader(text)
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
        raise InputError(f"{p}: no such file")
    with open(p, "rb") as handle:
        data = handle.read(MAX_BYTES + 1)
    if len(data) > MAX_BYTES:
        raise InputError(f"{p}: larger than {MAX_BYTES // 1024} KiB; this is not a postcal "
                         "configuration file")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"{p}: not UTF-8 text (byte {data[exc.start]:#04x} at offset "
                         f"{exc.start}); save the file as UTF-8") from None
    if "\x00" in text:
        raise InputError(f"{p}: holds NUL bytes; this is not a YAML text file")
    return loads(text, str(p))


__all__ = ["StrictLoader", "load_yaml", "loads"]
