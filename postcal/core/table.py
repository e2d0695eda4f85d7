"""The table of a block's rows (``Block.table``): a pyarrow Table, and the few operations
postcal does on it, without pandas (whose import alone costs 0.5 s of every run).

The table holds the rows as read: the id and extra columns as text, x, y, z as float64.  The
reader (:mod:`postcal.io.block`) makes it; the correction (:mod:`postcal.core.correction`) and
the adjustment's output replace columns of it; the CSV writer writes it.  A pandas DataFrame in
the block.csv schema (what the simulator and the tests build) is converted once
(:func:`as_arrow`).

pyarrow imports pandas (where it is installed) on its first conversion between numpy and arrow
(``Array.to_numpy``, ``pyarrow.array``, a Python scalar given to a compute function): it asks
pandas for its version.  So numbers cross here through their buffers (:func:`to_numpy`,
:func:`from_numpy`: the same bytes, no conversion), text through Python lists.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

__all__ = ["SPACE", "as_arrow", "cell", "codes", "encoded", "from_numpy", "numbers", "strings",
           "to_numpy", "with_column"]

# every character of Python's str.isspace (str.strip removes these): Unicode's White_Space
# and the four information separators U+001C-U+001F
SPACE = ("\t\n\x0b\x0c\r\x1c\x1d\x1e\x1f \x85\xa0\u1680\u2000\u2001\u2002\u2003\u2004\u2005"
         "\u2006\u2007\u2008\u2009\u200a\u2028\u2029\u202f\u205f\u3000")


def strings(values: Any) -> pa.Array:
    """An arrow string array of a sequence of str (through its UTF-8 bytes)."""
    data = [str(v).encode("utf-8", "surrogatepass") for v in values]
    offsets = np.zeros(len(data) + 1, dtype=np.int64)
    np.cumsum([len(b) for b in data], out=offsets[1:])
    return pa.Array.from_buffers(pa.large_string(), len(data),
                                 [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(data))]
                                 ).cast(pa.string())


def from_numpy(values: np.ndarray, null: np.ndarray | None = None) -> pa.Array:
    """An arrow array of a numeric or bool numpy array (its buffer, no conversion); ``null``:
    the cells to mark empty."""
    values = np.ascontiguousarray(values)
    validity = None
    if null is not None and null.any():
        validity = pa.py_buffer(np.packbits(~null, bitorder="little"))
    if values.dtype == bool:
        return pa.Array.from_buffers(pa.bool_(), values.size,
                                     [validity, pa.py_buffer(np.packbits(values, bitorder="little"))])
    return pa.Array.from_buffers(pa.from_numpy_dtype(values.dtype), values.size,
                                 [validity, pa.py_buffer(values)])


def to_numpy(column: pa.Array | pa.ChunkedArray, out: np.ndarray | None = None) -> np.ndarray:
    """A numeric or bool arrow column as a numpy array (floats: NaN where a cell is empty),
    chunk by chunk into ``out`` (a 1-d array or view of its length) where given."""
    chunks = column.chunks if isinstance(column, pa.ChunkedArray) else [column]
    if out is None:
        if len(chunks) != 1:
            return to_numpy(column.combine_chunks())
        out = np.empty(len(chunks[0]), dtype=_dtype(column.type) if chunks[0].null_count == 0
                       or not pa.types.is_integer(column.type) else float)
    at = 0
    for array in chunks:
        n, offset = len(array), array.offset
        validity, data = array.buffers()[:2]
        if pa.types.is_boolean(array.type):
            bits = np.unpackbits(np.frombuffer(data, np.uint8), bitorder="little")
            values: np.ndarray = bits[offset:offset + n].astype(bool)
        else:
            values = np.frombuffer(data, dtype=_dtype(array.type), count=offset + n)[offset:]
        if validity is not None and array.null_count:
            ok = np.unpackbits(np.frombuffer(validity, np.uint8), bitorder="little")[offset:offset + n]
            values = np.where(ok.astype(bool), values, np.nan)
        out[at:at + n] = values
        at += n
    return out


def _dtype(kind: pa.DataType) -> np.dtype[Any]:
    """The numpy type of an arrow type."""
    dtype: np.dtype[Any] = np.dtype(kind.to_pandas_dtype())
    return dtype


def as_arrow(table: Any, text: tuple[str, ...] = ()) -> pa.Table:
    """``table`` as a pyarrow Table (a pandas DataFrame converted, its index dropped), the
    columns ``text`` cast to strings where they are not."""
    if not isinstance(table, pa.Table):
        table = pa.Table.from_pandas(table, preserve_index=False)
    for name in text:
        if name in table.column_names and not pa.types.is_string(table.schema.field(name).type):
            table = with_column(table, name, pc.cast(table.column(name), pa.string()))
    return table


def codes(column: pa.ChunkedArray | pa.Array, strip: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Integer codes (n,) of a column's values and the distinct values (object array of str),
    in the order of first appearance (as ``pandas.factorize``).  ``strip``: the values taken
    without the white space around them (``str.strip``: ``"P1 "`` is ``"P1"``), looked at only
    where one begins or ends with white space."""
    enc = encoded(column)
    chunks = enc.chunks if isinstance(enc, pa.ChunkedArray) else [enc]
    if not chunks:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=object)
    dictionary = chunks[-1].dictionary
    out = np.concatenate([to_numpy(c.indices) for c in chunks]).astype(np.int64)
    uniques = np.empty(len(dictionary), dtype=object)
    uniques[:] = dictionary.to_pylist()
    if not strip or len(dictionary) == 0:
        return out, uniques
    space = strings(SPACE)
    edge = pc.or_(pc.is_in(pc.utf8_slice_codeunits(dictionary, 0, 1), value_set=space),
                  pc.is_in(pc.utf8_slice_codeunits(dictionary, -1), value_set=space))
    which = np.flatnonzero(to_numpy(edge))
    if which.size == 0:
        return out, uniques
    clean = uniques.copy()
    clean[which] = [str(v).strip() for v in uniques[which]]
    new, merged = codes(strings(clean))
    return new[out], merged


def encoded(column: pa.ChunkedArray | pa.Array) -> pa.ChunkedArray | pa.Array:
    """A column dictionary-encoded, its chunks sharing one dictionary (the same values: the
    CSV writer writes them as they were; the ids of 8 M rows in a third of the memory)."""
    if not pa.types.is_dictionary(column.type):
        column = pc.dictionary_encode(column)
    chunks = column.chunks if isinstance(column, pa.ChunkedArray) else [column]
    if not chunks:
        return column
    first = chunks[-1].dictionary  # the chunks of one encoding share it
    if all(c.dictionary is first or c.dictionary.buffers()[-1].address == first.buffers()[-1].address
           and len(c.dictionary) == len(first) for c in chunks):
        return column
    return pc.dictionary_encode(column.cast(first.type).combine_chunks())


def cell(table: pa.Table, name: str, row: int) -> Any:
    """The value of column ``name`` in row ``row`` (for a message)."""
    return table.column(name)[int(row)].as_py()


def with_column(table: pa.Table, name: str, values: Any) -> pa.Table:
    """``table`` with column ``name`` replaced by ``values`` (an arrow array, or a numeric
    numpy array) in its place, or appended."""
    array = values if isinstance(values, (pa.Array, pa.ChunkedArray)) else from_numpy(values)
    if name in table.column_names:
        return table.set_column(table.column_names.index(name), name, array)
    return table.append_column(name, array)


def numbers(column: pa.ChunkedArray) -> tuple[np.ndarray, np.ndarray]:
    """A column of numbers (text or float) as float64 (NaN where a cell is empty or not a
    number) and the mask of the empty cells (empty or white space)."""
    if pa.types.is_floating(column.type) or pa.types.is_integer(column.type):
        empty = to_numpy(column.is_null())
        return to_numpy(column.cast(pa.float64())), empty
    text = pc.utf8_trim_whitespace(column.cast(pa.string()).combine_chunks())
    blank = strings([""])[0]
    is_empty = pc.or_kleene(pc.is_null(text), pc.equal(text, blank))
    empty = to_numpy(is_empty)
    cells = pc.if_else(is_empty, pa.nulls(len(text), pa.string()), text)
    try:
        values = to_numpy(pc.cast(cells, pa.float64()))
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):  # some cell is not a number
        keys, distinct = codes(pc.if_else(is_empty, strings([""] * len(text)), text))
        values = np.array([_number(v) for v in distinct], dtype=float)[keys]
    return np.where(empty, np.nan, values), empty


def _number(text: str) -> float:
    """A cell as a float (NaN: empty or not a number, as arrow reads numbers)."""
    if not text:
        return np.nan
    try:
        value = pc.cast(strings([text]), pa.float64())[0].as_py()
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return np.nan
    return np.nan if value is None else float(value)
