"""Text of the input files: opening, the checks of raw bytes, the header line, physical lines.

The helpers every CSV reader of postcal shares (:mod:`postcal.io.block`, :mod:`postcal.io.tables`,
the formation's readers): a path, ``'-'`` (standard input, read with a limit) or a stream opened
as text; compressed, binary and non-UTF-8 data refused with a message saying what they are; the
header line parsed; the physical line of every row where blank lines intervene; the natural
order of ids (S2 before S10).
"""

from __future__ import annotations

import io
import os
import re
import sys
from pathlib import Path
from typing import IO, Any

import numpy as np

from ..errors import InputError, printable
from .inputcheck import BadByte, bad_byte, file_bad_byte, not_a_file, read_bounded

__all__ = ["check_file_text", "check_text", "csv_header", "file_row_lines", "open_text", "row_lines", "stream_bytes"]

_BLANK_LINE = re.compile(rb"\n[ \t\r]*\n")  # an empty or white line between two rows


def open_text(src: str | os.PathLike[str] | IO[str]) -> tuple[Any, str]:
    if isinstance(src, (str, os.PathLike)):
        path = Path(src)
        if str(src) == "-":  # bytes: a non-UTF-8 stdin is a message, not a decoding crash
            stdin = getattr(sys.stdin, "buffer", sys.stdin)  # read with a limit, checked as read
            data = read_bounded(stdin, "<stdin>", what="CSV text",
                                head=lambda b: check_text(b, "<stdin>", partial=True))
            return io.BytesIO(data), "<stdin>"
        if not path.is_file():
            raise InputError(not_a_file(path))
        return path, printable(str(path))  # the name in messages: bytes that are not UTF-8 escaped
    return src, printable(str(getattr(src, "name", "<stream>")))


def _as_bytes(data: Any) -> bytes:
    return data.encode("utf-8", "surrogateescape") if isinstance(data, str) else bytes(data)


def stream_bytes(src: Any) -> bytes:
    return _as_bytes(src.read())


def check_text(data: bytes, source: str, partial: bool = False) -> None:
    """Refuse compressed, binary and non-UTF-8 data with a message saying what it is and the
    line of the first bad byte, wherever it is (``partial``: the data are the head of a stream,
    perhaps cut inside a character)."""
    _check_magic(data, source)
    _refuse(bad_byte(data, partial), source)


def _check_magic(data: bytes, source: str) -> None:
    if data[:2] in (b"\xff\xfe", b"\xfe\xff"):  # the byte order mark of UTF-16
        raise InputError(f"{source}: the text is UTF-16 (byte order mark {data[:2].hex()}), not "
                         "UTF-8; save it as UTF-8 (e.g. iconv -f utf-16 -t utf-8)")
    if data[:2] == b"\x1f\x8b":
        raise InputError(f"{source}: the data are gzip-compressed; decompress them first (gunzip)")
    if data[:4] in (b"PK\x03\x04", b"BZh9") or data[:6] == b"\xfd7zXZ\x00":
        raise InputError(f"{source}: the data are a compressed archive, not CSV text; unpack it first")


def _refuse(bad: BadByte | None, source: str) -> None:
    """The message of the first byte that cannot be CSV text."""
    if bad is None:
        return
    if bad.kind == "nul":
        raise InputError(f"{source}: line {bad.line}: the data hold NUL bytes: a binary file or "
                         "a damaged one, not CSV text; remove the NUL bytes (tr -d '\\000')")
    raise InputError(f"{source}: line {bad.line}: not UTF-8 text (byte {bad.value:#04x}); save "
                     "the file as UTF-8 (e.g. iconv -f latin1 -t utf-8)")


def check_file_text(path: Path, source: str) -> None:
    """:func:`check_text` of a whole file, read in chunks: compressed data named from its head,
    then every byte checked (a NUL would make another id of a point and be copied into the
    outputs; a byte that is not UTF-8 is named with its line, not as a parser's position)."""
    with open(path, "rb") as handle:
        _check_magic(handle.read(8), source)
    _refuse(file_bad_byte(path), source)


def row_lines(data: bytes) -> np.ndarray | None:
    """Physical line of every data row if the file has blank lines (the readers skip them)."""
    body = data.rstrip(b" \t\r\n")
    if not _BLANK_LINE.search(body):
        return None
    lines = body.split(b"\n")
    return np.array([i for i, text in enumerate(lines[1:], start=2) if text.strip()],
                    dtype=np.int64)


def file_row_lines(path: Path) -> np.ndarray | None:
    """:func:`row_lines` of a file, reading it whole only if it has blank lines."""
    tail = b""
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 24):
            last = len(chunk) < 1 << 24
            if _BLANK_LINE.search(tail + (chunk.rstrip(b" \t\r\n") if last else chunk)):
                return row_lines(path.read_bytes())
            tail = chunk[-64:]
    return None


def csv_header(data: bytes, source: str) -> list[str]:
    import csv

    head = data[:1 << 16]
    if head[:2] == b"\x1f\x8b":
        raise InputError(f"{source}: the file is gzip-compressed; decompress it first (gunzip)")
    if b"\n" not in head and b"\r" in head.rstrip(b"\r"):
        raise InputError(f"{source}: the lines end in CR only (old Mac text); save the file with "
                         "LF or CRLF line endings")
    first = head[:head.find(b"\n")] if b"\n" in head else head
    try:
        line = first.decode("utf-8-sig").rstrip("\r")
    except UnicodeDecodeError as exc:
        raise InputError(f"{source}: cannot read the header line: {exc}; postcal reads UTF-8 "
                         "text") from None
    if not line.strip():
        raise InputError(f"{source}: the file is empty; it needs a header line and rows")
    try:
        return next(csv.reader([line]))
    except csv.Error as exc:
        raise InputError(f"{source}: cannot read the header line ({exc}); postcal reads "
                         "comma-separated UTF-8 text") from None


