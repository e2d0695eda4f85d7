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


# --- Dorozhynsky and Mischenko, "Mathematical models of a priori accuracy estimation in
# photogrammetry" (the paper of docs/method.md sections 9 and 11) -------------------------------
#
# The tables as printed, in the paper's row and column order.  The text we have is an OCR copy:
# where it lost a sign, a decimal point, a digit or a whole entry, the entry is restored from
# the mirror entry (Q_xi is symmetric), from the other table (G_xi_x and G_xi_y mirror each
# other) or from the pattern of the row, and the comment says which.  The Q_xi tables are on
# p. 193 (the page number the text shows above them); the G tables follow in section 3 on the
# next pages, whose numbers the text lost.  DM_DIFFERS lists the printed entries postcal does
# not reproduce; docs/method.md says why for each.  The tests: tests/stats/test_paper_tables.py.

DM_TERMS = ("1", "x", "y", "x2", "xy", "y2", "x3", "x2y", "xy2", "y3")  # a0 .. a9 of the cubic


def dm_table(text: str) -> list[list[float]]:
    """A printed table written as rows of numbers separated by blanks."""
    return [[float(v) for v in line.split()] for line in text.strip().splitlines()]


# Q_xi (9) of the cubic, section 2, p. 193, "for schema 1", "for schema 2", "for schema 3".
# Restored: schema 1 a0-a3 "-061" (-0.61), a6-a1 "2.27" (the mirror a1-a6 is -2.27), a9-a2
# "-227" and a9-a9 "221"; schema 2 a3-a0 "0.50" (mirror -0.50); schema 3 a2-a9 "0.47" (mirror
# -0.47), a4-a4 "0.1" (every other entry has two decimals: 0.10), a4-a9 "0.".
DM_Q_XI = {
    1: dm_table("""
 0.90  0     0    -0.61  0    -0.61  0     0     0     0
 0     2.57  0     0     0     0    -2.27  0    -0.67  0
 0     0     2.57  0     0     0     0    -0.67  0    -2.27
-0.61  0     0     0.56  0     0.33  0     0     0     0
 0     0     0     0     0.17  0     0     0     0     0
-0.61  0     0     0.33  0     0.56  0     0     0     0
 0    -2.27  0     0     0     0     2.21  0     0.38  0
 0     0    -0.67  0     0     0     0     0.57  0     0.38
 0    -0.67  0     0     0     0     0.38  0     0.57  0
 0     0    -2.27  0     0     0     0     0.38  0     2.21
"""),
    2: dm_table("""
 0.72  0     0    -0.50  0    -0.50  0     0     0     0
 0     1.93  0     0     0     0    -1.69  0    -0.62  0
 0     0     1.93  0     0     0     0    -0.62  0    -1.69
-0.50  0     0     0.45  0     0.29  0     0     0     0
 0     0     0     0     0.12  0     0     0     0     0
-0.50  0     0     0.29  0     0.45  0     0     0     0
 0    -1.69  0     0     0     0     1.62  0     0.40  0
 0     0    -0.62  0     0     0     0     0.48  0     0.40
 0    -0.62  0     0     0     0     0.40  0     0.48  0
 0     0    -1.69  0     0     0     0     0.40  0     1.62
"""),
    3: dm_table("""
 0.16  0     0    -0.12  0    -0.12  0     0     0     0
 0     0.50  0     0     0     0    -0.47  0    -0.17  0
 0     0     0.50  0     0     0     0    -0.17  0    -0.47
-0.12  0     0     0.19  0     0.05  0     0     0     0
 0     0     0     0     0.10  0     0     0     0     0
-0.12  0     0     0.05  0     0.19  0     0     0     0
 0    -0.47  0     0     0     0     0.57  0     0.03  0
 0     0    -0.17  0     0     0     0     0.32  0     0.03
 0    -0.17  0     0     0     0     0.03  0     0.32  0
 0     0    -0.47  0     0     0     0     0.03  0     0.57
"""),
}

# D_v (12) = s^2 times the sum of Q_xi, printed under each table to one decimal: "0.9", "0.70"
# (the entries of that table sum to 0.74: a one-decimal 0.7), "0.6".
DM_DV = {1: 0.9, 2: 0.7, 3: 0.6}

# G_u_xi (25) of the cubic for the unmodelled 4th-order terms, section 3, "for schemes 1, 2"
# (the values are scheme 2's) and "for schema 3"; rows DM_TERMS, columns DM_FOURTH; "sum" the
# printed row Sigma.  Restored: the lost zero row y (both tables); schemes 1, 2 a0-x4 "0.05"
# (the row is symmetric in x and y: -0.05); schema 3 a0-x4 and a0-y4 (one "0.20" left: -0.20,
# the sum 1.00 = -0.20 + 1.13 + 0.07 needs the sign) and a5-y4 (1.13, the mirror of a3-x4).
DM_FOURTH = ("xy3", "x2y2", "x3y", "x4", "y4")
_DM_G4_ROWS = """
 0     {0}   0     {1}   {1}
 0     0     0     0     0
 0     0     0     0     0
 0     {2}   0     {3}   {4}
 {5}   0     {5}   0     0
 0     {2}   0     {4}   {3}
 0     0     0     0     0
 0     0     0     0     0
 0     0     0     0     0
 0     0     0     0     0
"""
DM_G_U_XI = {
    2: dm_table(_DM_G4_ROWS.format("-0.99", "-0.05", "1.0", "1.07", "-0.08", "0.83")),
    3: dm_table(_DM_G4_ROWS.format("-0.37", "-0.20", "0.58", "1.13", "0.07", "0.78")),
}
DM_G_U_XI_SUM = {2: [0.83, 1.01, 0.83, 0.94, 0.94], 3: [0.78, 0.79, 0.78, 1.00, 1.00]}

# G_xi_x and G_xi_y (25) of the resection of a vertical photo, section 3 ("for schema 2 of the
# point location"): rows Xs, Ys, Zs, phi (the paper's alpha), omega, kappa; columns b0 .. b9 =
# DM_RESECTION_TERMS; "sum" the printed row Sigma of G_xi_y.  Restored: G_xi_x rows Xs, Ys and
# omega lost their last zero; G_xi_x omega-xy "0.660" (G_xi_y phi-xy, its mirror: 0.60).
DM_RESECTION_TERMS = ("1", "x", "y", "xy", "x2", "y2", "xy2", "x2y", "x3", "y3")
DM_G_XI_X = dm_table("""
 1     0     0     0    -0.08  0.56  0     0     0     0
 0     0     0    -0.92  0     0     0     0     0     0
 0     0.5   0     0     0     0     0.25  0     0.42  0
 0     0     0     0     0.40 -0.02  0     0     0     0
 0     0     0     0.60  0     0     0     0     0     0
 0     0    -0.5   0     0     0     0    -0.25  0    -0.42
""")
DM_G_XI_Y = dm_table("""
 0     0     0    -0.92  0     0     0     0     0     0
 1     0     0     0     0.56 -0.08  0     0     0     0
 0     0     0.5   0     0     0     0     0.25  0     0.42
 0     0     0     0.60  0     0     0     0     0     0
 0     0     0     0    -0.02  0.40  0     0     0     0
 0    -0.5   0     0     0     0    -0.25  0    -0.42  0
""")
DM_G_XI_Y_SUM = [1, -0.5, 0.5, -0.32, 0.54, 0.32, -0.25, -0.25, -0.42, 0.42]

# The printed entries postcal does not reproduce (docs/method.md sections 9 and 11 say why):
# (table, row, column) -> the value postcal gives, to four decimals.
DM_DIFFERS = {
    # the border identity xi^2 eta^2 = xi^2 + eta^2 - 1 makes these exact: -1 and 1
    ("G_u_xi 2", "1", "x2y2"): -1.0, ("G_u_xi 2 sum", "sum", "x2y2"): 1.0,
    # cross terms of x4 and y4 0.007 to 0.014 off the print (and so the paper's sums of its
    # printed entries, 1.00 = -0.20 + 1.13 + 0.07): no layout we tried brings them to it
    ("G_u_xi 2", "1", "x4"): -0.0594, ("G_u_xi 2", "1", "y4"): -0.0594,
    ("G_u_xi 2", "x2", "y4"): -0.0690, ("G_u_xi 2", "y2", "x4"): -0.0690,
    ("G_u_xi 3", "x2", "x4"): 1.1227, ("G_u_xi 3", "y2", "y4"): 1.1227,
    ("G_u_xi 3", "x2", "y4"): 0.0559, ("G_u_xi 3", "y2", "x4"): 0.0559,
    ("G_u_xi 3 sum", "sum", "x4"): 0.9781, ("G_u_xi 3 sum", "sum", "y4"): 0.9781,
    # a rotation moves x by +eta and y by -xi (normalised): kappa cannot take both with a minus
    ("G_xi_x", "kappa", "y"): 0.5, ("G_xi_x", "kappa", "x2y"): 0.25,
    ("G_xi_x", "kappa", "y3"): 0.425,
    # the column x2y of G_xi_y has the single entry Zs +0.25: its sum is +0.25
    ("G_xi_y sum", "sum", "x2y"): 0.25,
}
