"""What a computation says besides its numbers, as typed records on its result: diagnostics
(what it found unusual but not fatal, :class:`Diagnostic`) and notes (which method ran, what
the datum allows, :class:`Note`).

A :class:`Diagnostic` has a code (``"<kind>.<what>"``, the kind one of :data:`KINDS`), the ids it
is about (points, strips, parameters) and the text a user reads.  The library returns them on
the result (``SolveResult.diagnostics``, ``AdjustResult.diagnostics``) and prints nothing; the
command line says each once (the [[Warnings]] of the summary, or stderr).  A library user who
wants them as Python warnings issues them::

    for d in result.diagnostics:
        warnings.warn(d.text, d.category)

A note may name settings (:func:`postcal.errors.reword`): its ``text`` names them in the
library's words, :meth:`Note.worded` in others (the command line's flags).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from ..errors import (
    BlunderWarning,
    CongruencyWarning,
    CorrelationWarning,
    DataWarning,
    EstimabilityWarning,
    PostcalWarning,
    reword,
)

__all__ = ["KINDS", "Diagnostic", "Note", "unique"]

# the kind of a diagnostic (the part of its code before the dot) -> its warning class
KINDS: dict[str, type[PostcalWarning]] = {
    "data": DataWarning, "estimability": EstimabilityWarning, "congruency": CongruencyWarning,
    "correlation": CorrelationWarning, "blunder": BlunderWarning,
}


@dataclass(frozen=True)
class Diagnostic:
    """One finding: ``code`` (e.g. ``"data.single-model-points"``), the ``ids`` it names and
    the ``text`` a user reads (complete: it names the file, the ids and what to check)."""

    code: str
    text: str
    ids: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.code.split(".", 1)[0] not in KINDS:
            raise ValueError(f"diagnostic code {self.code!r}: its kind is not one of {list(KINDS)}")

    @property
    def category(self) -> type[PostcalWarning]:
        """The warning class of its kind (:mod:`postcal.errors`)."""
        return KINDS[self.code.split(".", 1)[0]]

    def __str__(self) -> str:
        return self.text


def unique(diagnostics: Iterable[Diagnostic]) -> tuple[Diagnostic, ...]:
    """The diagnostics in order, each text once (the same finding of two adjustments)."""
    seen: dict[str, Diagnostic] = {}
    for d in diagnostics:
        seen.setdefault(d.text, d)
    return tuple(seen.values())


@dataclass(frozen=True)
class Note:
    """A note of a result: ``code`` (e.g. ``"method"``, ``"datum.free"``) and its text, whose
    ``template`` names settings as fields ``{name}`` (:data:`postcal.errors.SETTING_WORDS`)."""

    code: str
    template: str

    @property
    def text(self) -> str:
        """In the library's words."""
        return reword(self.template)

    def worded(self, words: Mapping[str, str] | None = None) -> str:
        """In ``words`` (None: the library's)."""
        return reword(self.template, words)

    def __str__(self) -> str:
        return self.text
