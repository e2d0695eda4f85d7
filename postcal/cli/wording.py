"""The command line's words for the settings the library's messages name (fields ``{name}`` of
:data:`postcal.errors.SETTING_WORDS`): its flags.  The report, the summary and the errors of a
command name them so (:func:`postcal.errors.reword`); the library names its arguments and
configuration keys."""

from __future__ import annotations

__all__ = ["FLAGS"]

FLAGS: dict[str, str] = {
    "control": "--control",
    "control_file": "--control control.csv",
    "unconverged": "--write-unconverged",
    "focal_length": "--focal-length",
    "every_strip": "--full or postcal report",
    "strips": "--strips",
}
