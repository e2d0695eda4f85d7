"""BLAS thread control for the command line, and the environment variables postcal reads.

numpy's OpenBLAS starts as many threads as there are cores, even for the tiny products postcal
makes (7 x 7 blocks, K x K normals): on a shared machine, when another process holds a core, a
2-thread product waits for it and loses up to 40 times.  The command line therefore runs BLAS
with one thread unless told otherwise (``--threads`` or the ``POSTCAL_THREADS`` environment
variable).  The same thread count writes the same bytes from run to run; another thread count
the same numbers up to the rounding of BLAS's blocked kernels, which sum in another order (1e-9
relative in the CSV files, 1e-6 in report.json: docs/validation.md, BLAS threads).

Every environment variable postcal reads is here (:data:`ENVIRONMENT`, docs/cli.md section
"Environment"), read by :func:`env_value` (empty counts as unset) and checked where it is read
(:func:`requested`, :func:`factor_method`; the command line reads both before a command
starts): a bad value is an :class:`~postcal.errors.InputError` naming the variable (exit 2).
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
from collections.abc import Iterator

from .errors import InputError

ENV = "POSTCAL_THREADS"
FACTOR_ENV = "POSTCAL_FACTOR"
FACTOR_METHODS = ("auto", "banded", "superlu", "cholmod", "subblocks")  # postcal.linalg.ordering.METHODS
# every environment variable postcal reads, with what it sets
ENVIRONMENT = {
    ENV: "BLAS threads when --threads is not given: an integer from 0 (all cores) to 4096, or "
         "auto (default 1)",
    FACTOR_ENV: "the factorisation of the model systems instead of the automatic choice: "
                "auto, banded, superlu, cholmod or subblocks (both need cvxopt)",
}
# the variables the BLAS and threading libraries read at load time (OpenBLAS, OpenMP, MKL,
# Accelerate, numexpr): set before numpy is imported, by the CLI and for batch workers
BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
            "NUMEXPR_NUM_THREADS")
DEFAULT = 1
MAX = 4096  # more threads than any machine has cores: a typing error (and beyond a C int)


def env_value(name: str) -> str | None:
    """The value of the environment variable ``name`` (one of :data:`ENVIRONMENT`), stripped;
    None where it is unset or empty."""
    raw = os.environ.get(name, "").strip()
    return raw or None


def requested(value: int | str | None = None) -> int:
    """The thread count to use: ``value`` if given, else ``$POSTCAL_THREADS``, else 1.

    0 or "auto" means: leave BLAS's own choice (all cores).

    Raises ValueError for anything else than an integer from 0 to :data:`MAX` or "auto"; an
    :class:`~postcal.errors.InputError` (a ValueError) naming ``$POSTCAL_THREADS`` where the
    value came from there.
    """
    if value is None:
        env = env_value(ENV)
        if env is None:
            return DEFAULT
        try:
            return requested(env)
        except ValueError as exc:
            raise InputError(f"${ENV} is {env!r}: {exc}; set it to an integer from 0 (all cores) "
                             f"to {MAX} or 'auto', or unset it (default {DEFAULT})") from None
    raw = value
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


def factor_method() -> str:
    """``$POSTCAL_FACTOR``: the factorisation that replaces the automatic choice ("auto" where
    unset or empty).

    Raises
    ------
    InputError
        Naming the variable: a value that is not a method, or "cholmod" or "subblocks"
        without cvxopt.
    """
    raw = env_value(FACTOR_ENV)
    if raw is None:
        return "auto"
    if raw not in FACTOR_METHODS:
        raise InputError(f"${FACTOR_ENV} is {raw!r}; set it to one of {', '.join(FACTOR_METHODS)} "
                         "(the factorisation of the model systems), or unset it (auto)")
    if raw in ("cholmod", "subblocks") and importlib.util.find_spec("cvxopt") is None:
        raise InputError(f"${FACTOR_ENV} is {raw!r}, which needs the cvxopt package (pip install "
                         "cvxopt; in a clone pip install -e '.[cholmod]'); install it, or unset "
                         f"${FACTOR_ENV}")
    return raw

