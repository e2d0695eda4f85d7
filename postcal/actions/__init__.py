"""One action per command: read, run the library, write; each returns a result.

:mod:`.solve` (``postcal solve``, and each block of ``postcal batch``), :mod:`.adjust`,
:mod:`.form`, :mod:`.simulate`, and for ``postcal predict`` :mod:`.predict` (a block),
:mod:`.polynomial` and :mod:`.resection`.  The command-line modules (:mod:`postcal.cli`) parse,
plan the outputs, call an action and echo; an action never imports them.
"""
