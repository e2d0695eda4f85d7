"""Checks every reader applies before it trusts an input (issue 24).

* :func:`not_a_file`: what a path that is not a regular file is (a folder, a FIFO, a device),
  for the message that refuses it.
* :func:`read_bounded`: a stream (stdin) read in chunks up to a size limit, refused as soon as
  it passes the limit or its first chunk shows binary data (``/dev/zero`` on stdin is refused
  after 64 KiB, not after all of the machine's memory).
* :func:`bad_byte` and :func:`file_bad_byte`: the first NUL byte or byte that is not UTF-8 of
  data or of a whole file (read in chunks: every byte, whatever the chunk), with its line.
* :func:`clean_id`: the one rule for ids in every input file: white space around an id (spaces,
  tabs) is not part of it (``"P001_01 "`` is ``P001_01``); everything else is kept as written.
"""

from __future__ import annotations

import codecs
import os
import stat
from collections.abc import Callable
from dataclasses import dataclass
from typing import IO, Any

from ..errors import InputError, printable

CHUNK = 1 << 16  # bytes read at a time from a stream
STDIN_LIMIT = 2 << 30  # bytes: a block from stdin larger than this must be given as a file


def not_a_file(path: str | os.PathLike[str], what: str = "file") -> str:
    """``"<path>: no such file"``, or what the path is instead of a regular file.

    Parameters
    ----------
    path : path-like
        The path given (not a regular file).
    what : str
        The kind of file expected, for the message ("file", "configuration file", "report").

    Returns
    -------
    str
        The message, naming the path and what to do.
    """
    p = printable(str(path))
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return f"{p}: no such {what}"
    if stat.S_ISDIR(mode):
        return f"{p}: is a folder, not a {what}"
    if stat.S_ISFIFO(mode):
        kind = "a named pipe (FIFO)"
    elif stat.S_ISCHR(mode):
        kind = "a character device"
    elif stat.S_ISSOCK(mode):
        kind = "a socket"
    elif stat.S_ISBLK(mode):
        kind = "a block device"
    else:
        kind = "not a regular file"
    return (f"{p}: is {kind}, not a {what}; postcal reads regular files (or '-' for stdin, "
            f"e.g. '- < {p}')")


def read_bounded(stream: IO[bytes] | Any, source: str, limit: int | None = None,
                 what: str = "input", text: bool = True,
                 head: Callable[[bytes], None] | None = None) -> bytes:
    """All bytes of ``stream``, read in chunks of :data:`CHUNK`, at most ``limit`` of them.

    Parameters
    ----------
    stream : binary stream (or a text stream, whose characters are encoded as UTF-8)
        Typically ``sys.stdin.buffer``.
    source : str
        Its name in messages (``<stdin>``).
    limit : int or None
        Largest accepted size, bytes (None: :data:`STDIN_LIMIT`); more is an
        :class:`InputError` as soon as it is read.
    what : str
        What the data should be, for the messages.
    text : bool
        Refuse NUL bytes in the first chunk (binary data such as ``/dev/zero``) at once.
    head : callable or None
        Instead of that: a check of the first chunk of its own (it raises InputError), e.g. one
        that names compressed data.

    Raises
    ------
    InputError
        The data are larger than ``limit`` or (``text``) start with binary data.
    """
    limit = STDIN_LIMIT if limit is None else limit
    parts: list[bytes] = []
    size = 0
    while True:
        chunk = stream.read(min(CHUNK, limit + 1 - size))
        if not chunk:
            break
        if isinstance(chunk, str):
            chunk = chunk.encode("utf-8", "surrogateescape")
        if head is not None and not parts:
            head(chunk)
        elif text and not parts and b"\x00" in chunk:
            line = chunk.count(b"\n", 0, chunk.index(b"\x00")) + 1
            raise InputError(f"{source}: line {line}: the data hold NUL bytes: binary data, "
                             f"not {what}")
        parts.append(chunk)
        size += len(chunk)
        if size > limit:
            raise InputError(f"{source}: more than {_size(limit)} of data; {what} from stdin is "
                             f"limited to {_size(limit)}: give a larger one as a file")
    return b"".join(parts)


def _size(n: int) -> str:
    for unit, scale in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= scale:
            return f"{n / scale:g} {unit}"
    return f"{n} bytes"


@dataclass(frozen=True)
class BadByte:
    """The first byte of a text input that cannot be text: a NUL, or a byte that is not UTF-8."""

    kind: str  # "nul" or "utf8"
    line: int  # its line, 1-based
    value: int  # the byte
    offset: int  # its offset from the start of the data, bytes


def _first_bad(chunk: bytes, decoder: codecs.IncrementalDecoder, final: bool
               ) -> tuple[str, int] | None:
    """(kind, offset into ``chunk``) of its first NUL or byte that is not UTF-8 (with what the
    decoder holds of a character begun in the chunk before), or None."""
    nul = chunk.find(b"\x00")
    bad = -1
    if not (chunk.isascii() and not decoder.getstate()[0]):
        held = len(decoder.getstate()[0])  # bytes of a character begun before this chunk
        try:
            decoder.decode(chunk, final)
        except UnicodeDecodeError as exc:
            bad = max(exc.start - held, 0)
    if nul >= 0 and (bad < 0 or nul <= bad):
        return "nul", nul
    return ("utf8", bad) if bad >= 0 else None


def bad_byte(data: bytes, partial: bool = False) -> BadByte | None:
    """The first NUL byte or byte that is not UTF-8 of ``data`` (``partial``: the data are the
    head of a stream, which may end inside a character), or None."""
    found = _first_bad(data, codecs.getincrementaldecoder("utf-8")(), final=not partial)
    if found is None:
        return None
    kind, at = found
    at = min(at, len(data) - 1)
    return BadByte(kind, data.count(b"\n", 0, at) + 1, data[at], at)


def file_bad_byte(path: str | os.PathLike[str], chunk: int = 1 << 24) -> BadByte | None:
    """:func:`bad_byte` of a whole file, read in chunks of ``chunk`` bytes: every byte is
    checked, a character cut by the end of a chunk is decoded with the next, and the line is
    counted over every chunk before."""
    decoder = codecs.getincrementaldecoder("utf-8")()
    offset, lines = 0, 0
    with open(path, "rb") as handle:
        data = handle.read(chunk)
        while data:
            following = handle.read(chunk)
            found = _first_bad(data, decoder, final=not following)
            if found is not None:
                kind, at = found
                at = min(at, len(data) - 1)
                return BadByte(kind, lines + data.count(b"\n", 0, at) + 1, data[at], offset + at)
            offset += len(data)
            lines += data.count(b"\n")
            data = following
    return None


def clean_id(text: str) -> str:
    """An id as every postcal reader takes it: white space around it removed (``str.strip``)."""
    return text.strip()


__all__ = ["CHUNK", "STDIN_LIMIT", "BadByte", "bad_byte", "clean_id", "file_bad_byte", "not_a_file",
           "read_bounded"]
