"""A small JSON Schema (draft 2020-12) validator for the schemas postcal ships.

``postcal report`` validates a report.json against ``postcal/schema/report.schema.json`` before it
draws anything, so that a dropped or retyped field is a message naming the file and the JSON
path, not a traceback in the figures.  The jsonschema package is a test dependency only (the
tests check the shipped schemas and reports with it); this module implements the subset of
keywords the shipped schemas use, no more, and refuses a schema with any other keyword (a test
runs it on both schemas), so that a new keyword cannot be silently ignored:

``$ref`` (to ``#/...`` in the same document), ``type``, ``const``, ``enum``, ``minimum``,
``maximum``, ``exclusiveMinimum``, ``exclusiveMaximum``, ``minLength``, ``pattern``, ``items``,
``minItems``, ``maxItems``, ``uniqueItems``, ``properties``, ``additionalProperties``,
``required``, ``minProperties``, ``maxProperties``, ``propertyNames``, ``dependentRequired``,
``unevaluatedProperties``, ``allOf``, ``anyOf``, ``oneOf``, ``if``/``then``/``else``, and the
annotations ``$schema``, ``$defs``, ``title``, ``description``.

The instance is checked for its nesting depth first (iteratively): deeper than :data:`MAX_DEPTH`
is refused before any recursion.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from functools import lru_cache
from typing import Any

MAX_DEPTH = 64  # levels of nesting of a JSON document (a postcal report has fewer than 10)

KEYWORDS = frozenset({
    "$ref", "type", "const", "enum", "minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum",
    "minLength", "pattern", "items", "minItems", "maxItems", "uniqueItems", "properties",
    "additionalProperties", "required", "minProperties", "maxProperties", "propertyNames",
    "dependentRequired", "unevaluatedProperties", "allOf", "anyOf", "oneOf", "if", "then", "else",
    "$schema", "$defs", "title", "description"})
_SUBSCHEMA_MAPS = ("properties", "$defs")
_SUBSCHEMA_LISTS = ("allOf", "anyOf", "oneOf")
_SUBSCHEMAS = ("items", "additionalProperties", "propertyNames", "unevaluatedProperties", "if",
               "then", "else")

Error = tuple[str, str]  # (JSON path, what is wrong)


class SchemaProblem(ValueError):
    """The schema uses a keyword this validator does not implement (a programming error)."""


def depth(value: Any) -> int:
    """Nesting depth of a JSON value (a scalar: 0), computed without recursion."""
    deepest = 0
    stack = [(value, 0)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict):
            v = list(v.values())
        if isinstance(v, list):
            deepest = max(deepest, d + 1)
            stack.extend((x, d + 1) for x in v if isinstance(x, (dict, list)))
    return deepest


def check_schema(schema: Any, where: str = "#") -> None:
    """Raise :class:`SchemaProblem` if the schema uses a keyword outside :data:`KEYWORDS`."""
    if isinstance(schema, bool):
        return
    if not isinstance(schema, dict):
        raise SchemaProblem(f"{where}: a schema is a mapping or a boolean")
    unknown = set(schema) - KEYWORDS
    if unknown:
        raise SchemaProblem(f"{where}: keyword {', '.join(sorted(unknown))} is not implemented")
    for k in _SUBSCHEMA_MAPS:
        for name, sub in schema.get(k, {}).items():
            check_schema(sub, f"{where}/{k}/{name}")
    for k in _SUBSCHEMA_LISTS:
        for i, sub in enumerate(schema.get(k, [])):
            check_schema(sub, f"{where}/{k}/{i}")
    for k in _SUBSCHEMAS:
        if k in schema:
            check_schema(schema[k], f"{where}/{k}")


def first_error(instance: Any, schema: Mapping[str, Any]) -> Error | None:
    """The first place where ``instance`` does not match ``schema`` (the root document of its
    ``$ref``), or None; the path is a JSON path such as ``$.strips.S1.parameters[3].sd``."""
    if depth(instance) > MAX_DEPTH:
        return "$", f"nested more than {MAX_DEPTH} levels deep"
    return _Validator(schema).check(instance, schema, "$")[0]


def _is_type(v: Any, t: str) -> bool:
    if t == "null":
        return v is None
    if t == "boolean":
        return isinstance(v, bool)
    if t == "object":
        return isinstance(v, dict)
    if t == "array":
        return isinstance(v, list)
    if t == "string":
        return isinstance(v, str)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    if t == "integer":
        return isinstance(v, int) or (math.isfinite(v) and float(v).is_integer())
    return t == "number"


def _equal(a: Any, b: Any) -> bool:
    """JSON equality: true is not 1, 1 is 1.0."""
    if isinstance(a, bool) or isinstance(b, bool):
        return isinstance(a, bool) and isinstance(b, bool) and a == b
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b
    return type(a) is type(b) and a == b


def _show(v: Any) -> str:
    text = repr(v) if not isinstance(v, (dict, list)) else type(v).__name__.replace(
        "dict", "a mapping").replace("list", "a list")
    return text if len(text) <= 40 else text[:37] + "..."


_TYPE_NAME = {"object": "a mapping", "array": "a list", "string": "text", "boolean": "true/false",
              "number": "a number", "integer": "a whole number"}
_JSON_TYPE = {dict: "a mapping", list: "a list", str: "text", bool: "true/false",
              type(None): "null", int: "a number", float: "a number"}


@lru_cache(maxsize=256)
def _pattern(text: str) -> re.Pattern[str]:
    return re.compile(text)


class _Validator:
    def __init__(self, root: Mapping[str, Any]) -> None:
        self.root = root

    def resolve(self, ref: str) -> Any:
        if not ref.startswith("#"):
            raise SchemaProblem(f"$ref {ref}: only references into the same document")
        node: Any = self.root
        for part in ref[1:].split("/")[1:]:
            node = node[part.replace("~1", "/").replace("~0", "~")]
        return node

    def check(self, v: Any, s: Any, path: str) -> tuple[Error | None, set[str]]:
        """(the first error, the names of the properties evaluated) of ``v`` against ``s``."""
        if s is True:
            return None, set()
        if s is False:
            return (path, "is not allowed here"), set()
        seen: set[str] = set()
        if "$ref" in s:
            err, got = self.check(v, self.resolve(s["$ref"]), path)
            if err:
                return err, seen
            seen |= got
        err = self._scalar(v, s, path)
        if err:
            return err, seen
        if isinstance(v, list):
            err = self._array(v, s, path)
            if err:
                return err, seen
        if isinstance(v, dict):
            err, got = self._object(v, s, path)
            if err:
                return err, seen
            seen |= got
        err, got = self._combined(v, s, path)
        if err:
            return err, seen
        seen |= got
        if isinstance(v, dict) and "unevaluatedProperties" in s:
            for k in v:
                if k not in seen:
                    err, _ = self.check(v[k], s["unevaluatedProperties"], f"{path}.{k}")
                    if err:
                        if s["unevaluatedProperties"] is False:
                            return (path, f"has an unknown field {k!r}"), seen
                        return err, seen
            seen |= set(v)
        return None, seen

    def _scalar(self, v: Any, s: Mapping[str, Any], path: str) -> Error | None:
        if "type" in s:
            types = s["type"] if isinstance(s["type"], list) else [s["type"]]
            if not any(_is_type(v, t) for t in types):
                want = " or ".join(_TYPE_NAME.get(str(t), str(t)) for t in types)
                return path, f"must be {want}, not {_JSON_TYPE.get(type(v), 'a value')} {_show(v)}"
        if "const" in s and not _equal(v, s["const"]):
            return path, f"must be {s['const']!r}, not {_show(v)}"
        if "enum" in s and not any(_equal(v, e) for e in s["enum"]):
            return path, f"must be one of {', '.join(map(repr, s['enum']))}, not {_show(v)}"
        if _is_type(v, "number"):
            if "minimum" in s and not v >= s["minimum"]:
                return path, f"must be at least {s['minimum']}, not {v!r}"
            if "maximum" in s and not v <= s["maximum"]:
                return path, f"must be at most {s['maximum']}, not {v!r}"
            if "exclusiveMinimum" in s and not v > s["exclusiveMinimum"]:
                return path, f"must be more than {s['exclusiveMinimum']}, not {v!r}"
            if "exclusiveMaximum" in s and not v < s["exclusiveMaximum"]:
                return path, f"must be less than {s['exclusiveMaximum']}, not {v!r}"
        if isinstance(v, str):
            if "minLength" in s and len(v) < s["minLength"]:
                return path, f"must have at least {s['minLength']} characters"
            if "pattern" in s and not _pattern(s["pattern"]).search(v):
                return path, f"{_show(v)} does not match the pattern {s['pattern']}"
        return None

    def _array(self, v: list[Any], s: Mapping[str, Any], path: str) -> Error | None:
        if "minItems" in s and len(v) < s["minItems"]:
            return path, f"must have at least {s['minItems']} elements, not {len(v)}"
        if "maxItems" in s and len(v) > s["maxItems"]:
            return path, f"must have at most {s['maxItems']} elements, not {len(v)}"
        if s.get("uniqueItems"):
            for i in range(len(v)):
                for j in range(i):
                    if _equal(v[i], v[j]):
                        return f"{path}[{i}]", f"repeats element {j}"
        if "items" in s:
            for i, x in enumerate(v):
                err, _ = self.check(x, s["items"], f"{path}[{i}]")
                if err:
                    return err
        return None

    def _object(self, v: dict[str, Any], s: Mapping[str, Any],
                path: str) -> tuple[Error | None, set[str]]:
        seen: set[str] = set()
        for k in s.get("required", ()):
            if k not in v:
                return (path, f"lacks the field {k!r}"), seen
        if "minProperties" in s and len(v) < s["minProperties"]:
            return (path, f"must have at least {s['minProperties']} fields"), seen
        if "maxProperties" in s and len(v) > s["maxProperties"]:
            return (path, f"must have at most {s['maxProperties']} fields"), seen
        for k, needs in s.get("dependentRequired", {}).items():
            if k in v:
                missing = [n for n in needs if n not in v]
                if missing:
                    return (path, f"has {k!r} but lacks {missing[0]!r}"), seen
        props = s.get("properties", {})
        for k, x in v.items():
            where = f"{path}.{k}"
            if "propertyNames" in s:
                err, _ = self.check(k, s["propertyNames"], where)
                if err:
                    return (path, f"has a field {k!r} that is not allowed here"), seen
            if k in props:
                err, _ = self.check(x, props[k], where)
                seen.add(k)
            elif "additionalProperties" in s:
                if s["additionalProperties"] is False:
                    return (path, f"has an unknown field {k!r}"), seen
                err, _ = self.check(x, s["additionalProperties"], where)
                seen.add(k)
            else:
                err = None
            if err:
                return err, seen
        return None, seen

    def _combined(self, v: Any, s: Mapping[str, Any], path: str) -> tuple[Error | None, set[str]]:
        seen: set[str] = set()
        for sub in s.get("allOf", ()):
            err, got = self.check(v, sub, path)
            if err:
                return err, seen
            seen |= got
        for key in ("anyOf", "oneOf"):
            if key not in s:
                continue
            errors, matched = [], 0
            for sub in s[key]:
                err, got = self.check(v, sub, path)
                if err:
                    errors.append(err)
                else:
                    matched += 1
                    seen |= got
                    if key == "anyOf":
                        break
            if not matched:
                deepest = max(errors, key=lambda e: e[0].count(".") + e[0].count("["))
                if deepest[0] == path:
                    return (path, f"matches none of its {len(errors)} allowed forms "
                            f"(e.g. {deepest[1]})"), seen
                return deepest, seen
            if key == "oneOf" and matched > 1:
                return (path, f"matches {matched} of its allowed forms, not exactly one"), seen
        if "if" in s:
            err, got = self.check(v, s["if"], path)
            branch = s.get("then" if err is None else "else")
            if err is None:
                seen |= got
            if branch is not None:
                err, got = self.check(v, branch, path)
                if err:
                    return err, seen
                seen |= got
        return None, seen


__all__ = ["KEYWORDS", "MAX_DEPTH", "SchemaProblem", "check_schema", "depth", "first_error"]
