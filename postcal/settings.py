"""Settings files as dataclasses, checked by one function: postcal.yaml (:mod:`postcal.config`),
sim.yaml (:mod:`postcal.simulation.photos`) and camera files (:mod:`postcal.formation.camera`).

Every key is a field of a frozen dataclass; a section is a field whose value is a dataclass.  A
key's type is its annotation (``float | None``: a number or null), a tuple key's shape that of
its default; everything else that is allowed is the field's metadata, a :class:`Rule` given with
:func:`key`: a range and its unit, the choices, whether 0 is allowed besides the range, a
shorter list padded with zeros, or a converter of its own.

:func:`overlay` lays a mapping (as read from YAML) over an instance: first every unknown key of
the mapping at once (with the closest known key), then every value, each message naming the
file, the key and what is allowed.  :meth:`Rule.allowed` is also the text docs/config.md shows.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, is_dataclass, replace
from typing import Any, TypeVar

from .errors import InputError

RULE = "postcal.rule"  # the metadata key of a field's Rule

T = TypeVar("T")


def _num(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


@dataclass(frozen=True)
class Rule:
    """What a key allows beyond its type."""

    lo: float | None = None  # smallest value (every element of a list)
    hi: float | None = None  # largest value
    unit: str = ""
    open: tuple[bool, bool] = (False, False)  # lo, hi themselves excluded
    zero: str = ""  # 0 allowed besides the range; what it means
    choices: tuple[Any, ...] = ()
    pad: bool = False  # a list may be shorter than the default (padded with zeros)
    why: str = ""  # the reason of the range, said in its message
    parse: Callable[[Any, str], Any] | None = None  # a converter of its own: (value, where)

    def allowed(self) -> str:
        """What is allowed, as the messages and the documentation say it."""
        if self.choices:
            if all(isinstance(c, (int, float)) for c in self.choices):
                return " or ".join(map(str, self.choices))
            return "one of " + ", ".join(map(str, self.choices))
        if self.lo is None or self.hi is None:
            return ""
        unit = f" {self.unit}" if self.unit else ""
        ends = {(True, True): " (both excluded)", (True, False): f" ({_num(self.lo)} excluded)",
                (False, True): f" ({_num(self.hi)} excluded)"}.get(self.open, "")
        zero = f", or 0 ({self.zero})" if self.zero else ""
        return f"between {_num(self.lo)} and {_num(self.hi)}{unit}{ends}{zero}"

    def inside(self, x: float) -> bool:
        if self.zero and x == 0:
            return True
        if self.lo is not None and (x < self.lo or (self.open[0] and x == self.lo)):
            return False
        return not (self.hi is not None and (x > self.hi or (self.open[1] and x == self.hi)))


def key(default: Any = dataclasses.MISSING, **rule: Any) -> Any:
    """A settings field: its default and its :class:`Rule` (keyword arguments)."""
    return dataclasses.field(default=default, metadata={RULE: Rule(**rule)})


def rule_of(f: dataclasses.Field[Any]) -> Rule:
    """The rule of a settings field (an empty one where it has none)."""
    r = f.metadata.get(RULE)
    return r if isinstance(r, Rule) else Rule()


def unknown_text(name: Any, known: list[str], prefix: str = "", what: str = "key") -> str:
    """``unknown key <prefix><name> (did you mean ...?); known keys: ...``."""
    close = difflib.get_close_matches(str(name), known, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    listed = "known keys" if what == "key" else "known"
    return f"unknown {what} {prefix}{name}{hint}; {listed}: {', '.join(known)}"


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite(v: Any) -> bool:
    try:
        return math.isfinite(v)
    except OverflowError:  # an integer beyond any float
        return False


def _numbers(v: Any) -> bool:
    if isinstance(v, (list, tuple)):
        return all(_numbers(x) for x in v)
    return _is_number(v) and _finite(v)


def _shape(v: Any) -> tuple[int, ...]:
    if isinstance(v, (list, tuple)):
        inner = {_shape(x) for x in v}
        if len(inner) > 1:
            return (-1,)  # ragged
        return (len(v), *(inner.pop() if inner else ()))
    return ()


def _plain(v: Any) -> Any:
    return [_plain(x) for x in v] if isinstance(v, (tuple, list)) else v


def _tuple(v: Any) -> Any:
    return tuple(_tuple(x) for x in v) if isinstance(v, (list, tuple)) else float(v)


def _flat(v: Any) -> list[float]:
    return [y for x in v for y in _flat(x)] if isinstance(v, (list, tuple)) else [v]


def _kind(hint: Any) -> tuple[Any, bool]:
    """(the type, null allowed) of an annotation."""
    args = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
    real = [a for a in args if a is not type(None)]
    return (real[0] if len(real) == 1 else hint), len(real) < len(args)


def check_value(value: Any, default: Any, hint: Any, rule: Rule, where: str) -> Any:
    """``value`` checked against a key's type (``hint``, shape of ``default``) and ``rule``;
    returns it converted (int to float, lists to tuples)."""
    if rule.parse is not None:
        return rule.parse(value, where)
    kind, nullable = _kind(hint)
    given = value
    if value is None and nullable:
        return None
    if rule.choices:
        if not any(value == c and type(value) is type(c) for c in rule.choices):
            raise InputError(f"{where} must be {rule.allowed()}, not {value!r}")
        return value
    origin = typing.get_origin(kind) or kind
    if origin is bool:
        if not isinstance(value, bool):
            raise InputError(f"{where} must be true or false, not {value!r}")
        return value
    if origin is str:
        if not isinstance(value, str):
            raise InputError(f"{where} must be text, not {value!r}")
        return value
    if origin is tuple:
        value = _list(value, default, rule, where)
        items = _flat(value)
    elif origin is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where} must be a whole number, not {value!r}")
        items = [value]
    else:
        if not _is_number(value):
            raise InputError(f"{where} must be a number, not {value!r}")
        if not _finite(value):
            allowed = f"; allowed: {rule.allowed()}" if rule.lo is not None else ""
            raise InputError(f"{where} must be a finite number, not {value}{allowed}")
        value = float(value)
        items = [value]
    bad = [x for x in items if not rule.inside(x)]
    if bad:
        each = ": every element" if origin is tuple else ""
        positive = ("be positive and " if rule.lo is not None and rule.lo > 0 >= bad[0] and not rule.zero
                    else "")
        why = f" {rule.why}" if rule.why else ""
        raise InputError(f"{where}{each} must {positive}lie {rule.allowed()}{why}, "
                         f"not {given!r}")
    return value


def check_key(obj: Any, name: str, value: Any, where: str) -> Any:
    """``value`` checked as key ``name`` of the settings dataclass ``obj`` (e.g. an option that
    overrides a key)."""
    f = next(f for f in fields(obj) if f.name == name)
    return check_value(value, getattr(obj, name), typing.get_type_hints(type(obj))[name],
                       rule_of(f), where)


def _list(value: Any, default: Any, rule: Rule, where: str) -> Any:
    shape = _shape(default)
    got = _shape(value)
    if rule.pad:
        ok = len(got) == 1 and 0 < got[0] <= shape[0]
        need = f"a list of at most {shape[0]} numbers"
    else:
        ok = got == shape
        need = f"a list of numbers shaped like {_plain(default)}"
    if not (ok and _numbers(value)):
        raise InputError(f"{where} must be {need}, not {value!r}")
    out = _tuple(value)
    return out + (0.0,) * (shape[0] - len(out)) if rule.pad else out


def overlay(base: T, data: Any, source: str, what: str = "settings",
            moved: Mapping[tuple[str, str], str] | None = None,
            skip: tuple[str, ...] = ()) -> T:
    """``base`` (a settings dataclass) with the keys of ``data`` (a mapping: sections of keys,
    and keys) laid over it.

    Unknown keys are reported all at once (``moved``: keys that went elsewhere, and where);
    ``skip``: fields that are not keys.  Raises :class:`InputError` naming ``source``.
    """
    if data is None:
        return base
    sections = {f.name for f in fields(base) if is_dataclass(getattr(base, f.name))}  # type: ignore[arg-type]
    keys = [f.name for f in fields(base) if f.name not in skip]  # type: ignore[arg-type]
    if not isinstance(data, dict):
        contents = "sections" if sections else f"keys ({', '.join(keys)})"
        raise InputError(f"{source}: the {what} must be a mapping of {contents}")
    moved = moved or {}
    top = "section" if sections else "key"
    unknown = [unknown_text(k, keys, what=top) for k in data if k not in keys]
    for sec, values in data.items():
        if sec in sections and isinstance(values, dict):
            known = [f.name for f in fields(getattr(base, sec))]
            unknown += [f"{sec}.{k} is no longer a key; use {moved[(sec, k)]}" if (sec, k) in moved
                        else unknown_text(k, known, f"{sec}.") for k in values if k not in known]
    if unknown:
        raise InputError(f"{source}: {unknown[0]}" if len(unknown) == 1 else
                         f"{source}: {len(unknown)} unknown or moved keys:\n  " + "\n  ".join(unknown))
    return _apply(base, data, source, sections)


def _apply(base: T, data: dict[Any, Any], source: str, sections: set[str], prefix: str = "") -> T:
    hints = typing.get_type_hints(type(base))
    by_name = {f.name: f for f in fields(base)}  # type: ignore[arg-type]
    updates: dict[str, Any] = {}
    for name, value in data.items():
        current = getattr(base, name)
        if name in sections:
            if value is None:
                continue
            if not isinstance(value, dict):
                raise InputError(f"{source}: section {name!r} must be a mapping of keys")
            updates[name] = _apply(current, value, source, set(), f"{name}.")
            continue
        updates[name] = check_value(value, current, hints[name], rule_of(by_name[name]),
                                    f"{source}: {prefix}{name}")
    out: T = replace(base, **updates)  # type: ignore[type-var]
    return out
