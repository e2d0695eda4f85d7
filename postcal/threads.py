"""BLAS thread control for the command line.

numpy's OpenBLAS starts as many threads as there are cores, even for the tiny products postcal
makes (7 x 7 blocks, K x K normals): on a shared machine, when another process holds a core, a
2-thread product waits for it and loses up to 40 times.  The command line therefore runs BLAS
with one thread unless told otherwise (``--threads`` or the ``POSTCAL_THREADS`` environment
variable).  The same thread count writes the same bytes from run to run; another thread count
the same numbers up to the rounding of BLAS's blocked kernels, which sum in another order (1e-9
relative in the CSV files, 1e-6 in report.json: docs/validation.md, BLAS threads).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

ENV = "POSTCAL_THREADS"
# the variables the BLAS and threading libraries read at load time (OpenBLAS, OpenMP, MKL,
# Accelerate, numexpr): set before numpy is imported, by the CLI and for batch workers
BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
            "NUMEXPR_NUM_THREADS")
DEFAULT = 1
MAX = 4096  # more threads than any machine has cores: a typing error (and beyond a C int)


def requested(value: int | str | None = None) -> int:
    """The thread count to use: ``value`` if given, else ``$POSTCAL_THREADS``, else 1.

    0 or "auto" means: leave BLAS's own choice (all cores).

    Raises ValueError for anything else than an integer from 0 to :data:`MAX` or "auto".
    """
    raw = value if value is not None else os.environ.get(ENV, DEFAULT)
    if isinstance(raw, str):
        raw = raw.strip().lower()
        if raw == "auto":
            return 0
        try:
            raw = int(raw)
        except ValueError:
            raise ValueError(f"threads must be a non-negative integer or 'auto', not {raw!r}") from None
    if not 0 <= raw <= MAX:
        raise ValueError(f"the number of threads must lie between 0 (all cores) and {MAX}, "
                         f"not {raw}")
    return int(raw)


@contextlib.contextmanager
def blas_threads(value: int | str | None = None) -> Iterator[int]:
    """Limit the BLAS (and OpenMP) thread pools inside the ``with`` block.

    Yields the limit in force (0: unlimited).  threadpoolctl is imported here, not at module
    level, so that ``postcal --help`` does not load numpy's BLAS to print help.
    """
    n = requested(value)
    if n == 0:
        yield 0
        return
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=n):
        yield n
