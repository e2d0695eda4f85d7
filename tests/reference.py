"""Independent reference values, kept in one place: numbers from published tables that the
statistics of postcal must reproduce, and where the frozen results of whole solves are.

None of these is computed by postcal.  A test that compares with a value from elsewhere takes it
from here, with its source.
"""

from __future__ import annotations

from pathlib import Path

# The frozen results: 6,073 numbers of three whole solves (direct and rigorous), kept to 1e-6
# relative by tests/fit/test_frozen.py; regenerated only for an intended, explained change.
FROZEN = Path(__file__).resolve().parent / "data" / "frozen"

# Standard normal quantiles (any table of the normal distribution, e.g. Abramowitz and Stegun
# 26.2): z(1 - 0.001 / 2), z(1 - 0.05 / 2), z(0.80).
Z_TWO_SIDED_0_001 = 3.2905
Z_TWO_SIDED_0_05 = 1.95996
Z_POWER_0_80 = 0.84162

# The critical value of one tie pair (3 rows) at alpha0 = 0.001 with the Sidak level of one row,
# 1 - (1 - 0.001)^(1/3) = 3.3344e-4: z(1 - 1.6672e-4).
SIDAK_ROW_LEVEL_0_001_3 = 3.33444e-4
Z_PAIR_0_001 = 3.5878

# Baarda's B method: the non-centrality of alpha0 = 0.1 %, beta0 = 20 % (Baarda 1968, table).
BAARDA_DELTA0_0_001_0_20 = 4.13

# Student's t, two-sided 5 %, 10 degrees of freedom (any t table).
T_TWO_SIDED_0_05_10 = 2.2281

# The mean square of a standard normal variate kept inside +-3.2905 (the truncation of the
# global test after snooping at 0.1 %): a numerical integration, 5 digits.
TRUNCATION_0_001 = 0.99541
