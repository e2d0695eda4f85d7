"""Exceptions and warnings of postcal.

Two families of errors matter to a user:

* :class:`InputError` -- the input (block file, control file, configuration, options) is wrong.
  The message names the file, the row or ids, and what to do.  The CLI exits with status 2.
* :class:`ComputationError` -- the input is valid but the requested computation cannot be done
  (e.g. nothing is estimable).  The CLI exits with status 1.

A message names the settings it asks for, never a command-line flag: its template holds a field
``{name}`` per setting (:data:`SETTING_WORDS`), which the library words with its arguments and
configuration keys and the command line with its flags (:func:`reword`, ``postcal.cli.wording``).

The library issues no warning: what a computation finds unusual is on its result
(:mod:`postcal.results.messages`); the warning classes below are their categories, for a user who
issues them (``warnings.warn(d.text, d.category)``) or filters them as a group.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from typing import TypeVar

# the settings a message may name, in the words of the library (a template's field {name})
SETTING_WORDS: dict[str, str] = {
    "control": "control given",  # "datum: free (no {control})"
    "control_file": "the argument control, a control.csv read by postcal.read_control",
    "unconverged": "the argument unconverged=True",
    "focal_length": "config.with_overrides(camera={'focal_length': f})",
    "every_strip": "postcal.summary(result, full=True) or the figures of postcal.report",
    "strips": "the argument strips, a strips.csv",
}

E = TypeVar("E", bound="PostcalError")


def reword(template: str, words: Mapping[str, str] | None = None) -> str:
    """``template`` with each field ``{name}`` of a setting replaced by its ``words``
    (:data:`SETTING_WORDS` by default); other braces are left as they are (a file name may hold
    them)."""
    for name, said in (SETTING_WORDS if words is None else words).items():
        template = template.replace("{" + name + "}", said)
    return template


class PostcalError(Exception):
    """Base class of all postcal errors."""

    template: str | None = None  # the message with its settings as fields (None: no setting)

    @classmethod
    def with_settings(cls: type[E], template: str) -> E:
        """The error of a message that names settings (fields ``{name}``): its text in the
        library's words, its template kept for the command line's."""
        exc = cls(reword(template))
        exc.template = template
        return exc

    def worded(self, words: Mapping[str, str]) -> str:
        """The message with the settings in ``words`` (the command line's flags)."""
        return str(self) if self.template is None else reword(self.template, words)


class InputError(PostcalError, ValueError):
    """Invalid input: a file, a configuration key or an option."""


class ComputationError(PostcalError, RuntimeError):
    """Valid input for which the requested computation cannot be carried out."""



class SingularModels(ComputationError):
    """A singular model system, with the local numbers of the models where it broke down
    (:func:`postcal.adjustment.geometry_checks.named` names them by id)."""

    def __init__(self, head: str, models: tuple[int, ...]) -> None:
        many = len(models) != 1
        where = (f"; local model number{'s' if many else ''} "
                 f"{', '.join(map(str, models[:5]))}") if models else ""
        super().__init__(head + where)
        self.head, self.models = head, models

class PostcalWarning(UserWarning):
    """Base class of postcal warnings."""


class EstimabilityWarning(PostcalWarning):
    """A requested parameter is not determined by the data."""


class CongruencyWarning(PostcalWarning):
    """A strip's parameters differ significantly from the rest of the block."""


class DataWarning(PostcalWarning):
    """Something in the data is unusual but not fatal (e.g. a tie point seen in one model)."""


class CorrelationWarning(PostcalWarning):
    """Two estimated parameters are correlated above the configured limit."""


class BlunderWarning(PostcalWarning):
    """Data snooping rejected observations as gross errors."""


def printable(text: str) -> str:
    """``text`` safe to print and to write as UTF-8: the bytes of a file name that are not UTF-8
    (which Python holds as lone surrogates, ``os.fsdecode``) shown as ``\\xf6``.

    A name that is valid UTF-8 is returned unchanged; ``bl\\udcf6ck.csv`` becomes
    ``bl\\xf6ck.csv``, the escape of the byte the file system holds.
    """
    if text.isascii():
        return text
    try:
        raw = text.encode("utf-8", "surrogateescape")
    except UnicodeEncodeError:  # a surrogate that no byte gave: escaped as it is
        return text.encode("utf-8", "backslashreplace").decode("utf-8")
    return raw.decode("utf-8", "backslashreplace")


@contextlib.contextmanager
def naming(source: str) -> Iterator[None]:
    """Errors of a computation on ``source`` name it (e.g. "no tie pairs", "singular")."""
    try:
        yield
    except (InputError, ComputationError) as exc:
        if source and source not in str(exc):
            named = type(exc)(f"{source}: {exc}")
            if exc.template is not None:
                named.template = f"{source}: {exc.template}"
            raise named from None
        raise
