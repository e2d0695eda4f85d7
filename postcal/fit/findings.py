"""What a solve says besides its numbers: the diagnostics (typed warnings,
:class:`~postcal.results.messages.Diagnostic`) and the notes on the method and the datum.

Each is made from the records of the solve (the tie pairs, the solutions, the congruency tests,
what the fitter found), never caught on the way: :func:`postcal.fit.solve.solve` puts them on
its result in the order the computation met them, and the command line says each once.
"""

from __future__ import annotations

import numpy as np

from ..config import Config
from ..core.block import KIND_PC, Block
from ..core.design import TiePairs
from ..results.messages import Diagnostic, Note
from ..results.records import Status
from ..results.solution import Congruency, Solution

__all__ = ["method_notes", "pair_diagnostics", "solution_diagnostics"]

# the base parameters whose estimability depends on the datum (the similarity-like part)
DATUM_LIKE = ("phi1", "kappa1", "phi2", "omega2", "kappa2")


def _count(n: int, noun: str) -> str:
    """'1 tie pair', '2 tie pairs'."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def pair_diagnostics(block: Block, pairs: TiePairs) -> tuple[Diagnostic, ...]:
    """The model points seen in one model only (kept in the output, not used)."""
    if not pairs.n_single:
        return ()
    counts = np.bincount(block.row_point, minlength=block.point_ids.size)
    lone = np.unique(block.row_point[(counts[block.row_point] == 1) & (block.kind != KIND_PC)])
    return (Diagnostic("data.single-model-points",
                       f"{block.source}: {_count(pairs.n_single, 'model point')} seen in one model only: "
                       "kept in the output, not used for estimation",
                       tuple(str(p) for p in block.point_ids[lone])),)


def solution_diagnostics(block_sol: Solution, cong: Congruency | None, blunders: int,
                         largest_w: float, cfg: Config) -> tuple[Diagnostic, ...]:
    """What the solutions show: strips not congruent, requested parameters not estimable,
    parameters correlated above ``estimation.correlation_warning``, ``blunders`` tie pairs
    rejected (the largest normalised residual ``largest_w``), a failed global test; in the
    order the solve meets them."""
    out = list(_congruency_as_a_whole(cong, cfg))
    bad = [p.name for p in block_sol.parameters if p.status is Status.NOT_ESTIMABLE
           and block_sol.estimate is not None and p.name in block_sol.estimate.param.names]
    if bad:
        out.append(Diagnostic("estimability.requested-not-estimable",
                              f"requested parameters not estimable block-wide: {', '.join(bad)}",
                              tuple(bad)))
    kept = cfg.estimation.block_from == "all"
    for sid, f in ((s, cong.per_strip[s]) for s in cong.rejected) if cong is not None else ():
        out.append(Diagnostic("congruency.strip-rejected",
                              f"strip {sid} is not congruent with the rest (F = {f.F:.2f}, "
                              f"p = {f.p_value:.3g}): " + (
                                  "kept in the block-wide solution (estimation.block_from is all)" if kept
                                  else "left out of the block-wide solution"), (sid,)))
    names, C = block_sol.correlations()
    limit = cfg.estimation.correlation_warning
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(C[i, j]) > limit:
                out.append(Diagnostic(
                    "correlation.above-limit",
                    f"block-wide parameters {names[i]} and {names[j]} are correlated "
                    f"{C[i, j]:+.3f} (above {limit}); read them together", (names[i], names[j])))
    if blunders:
        out.append(Diagnostic("blunder.tie-pairs-rejected",
                              f"data snooping rejected {_count(blunders, 'tie pair')} as gross errors "
                              f"(largest |w| {largest_w:.1f}); see [[Blunders]]"))
    test = block_sol.global_test
    if test is not None and test.failed:
        out.append(Diagnostic(
            "data.global-test-failed",
            f"global test: sigma0 = {test.sigma0_ratio:.3g} times the a priori sd "
            f"(chi2 = {test.statistic:.1f}, dof {test.dof}, p = {test.p_value:.3g}); the a "
            "priori sd of the discrepancies do not fit the data"))
    return tuple(out)


def _congruency_as_a_whole(cong: Congruency | None, cfg: Config) -> tuple[Diagnostic, ...]:
    """The strips fail the overall test but no single strip is rejected (block-wide from the
    strips not rejected)."""
    if cong is None or cfg.estimation.block_from == "all" or cong.final.passed is not False:
        return ()
    if len(cong.tested) == 2:  # the two tests against the rest are the overall test: one test
        pair = " and ".join(map(str, cong.tested))
        return (Diagnostic(
            "congruency.not-congruent-as-a-whole",
            f"strips {pair}, the only two testable, are not congruent (F test, p = "
            f"{cong.overall.p_value:.2g}): one test, which cannot say which of the two differs; "
            "block-wide from all strips (see [[Congruency]])"),)
    return (Diagnostic(
        "congruency.not-congruent-as-a-whole",
        "the strips are not congruent as a whole (overall F test of the remaining strips, "
        f"p = {cong.final.p_value:.2g}) but no single strip is identified at "
        f"{cong.control['controls']} {cfg.estimation.alpha}: block-wide from the strips not "
        "rejected"),)


def method_notes(method: str, controlled: bool, block_sol: Solution) -> tuple[Note, ...]:
    """Which method ran and why; the datum in the words of this run's estimability: the base
    parameters it leaves undetermined, the estimates that absorb them (status ``combined``)
    and, without control (``controlled`` False), that control could determine them (naming the
    setting ``control``)."""
    if method == "direct":
        return (Note("method.direct", "method: direct (the paper's fit of the tie-pair "
                     "discrepancies; right for models that were not adjusted, biased after a "
                     "block adjustment)"),)
    notes = [Note("method.rigorous", "method: rigorous (the parameters estimated with the "
                  "independent-model adjustment, unbiased after a block adjustment)")]
    lost = not_determined(block_sol)
    held = ""
    if lost:
        held = f"{', '.join(lost)} {'is' if len(lost) == 1 else 'are'} not determined here (held at 0"
        groups = _absorbing(block_sol)
        if groups:
            held += "; " + "; ".join(
                f"{', '.join(names)} absorb{'s' * (len(names) == 1)} {', '.join(what)}"
                for what, names in groups.items()) + ": status combined"
        held += ")"
    if not controlled:
        notes.append(Note("datum.free", "datum: free (no {control}): "
                          + (f"{held}; control ({{control_file}}) that fixes the datum can "
                             "determine what the tie points alone cannot" if lost else
                             "the tie points alone determine every parameter of the set")))
    elif lost:
        notes.append(Note("datum.not-determined", f"with this control, {held}: height control "
                          "inside the strips, e.g. along the block edges every few models, can "
                          "determine them"))
    return tuple(notes)


def _absorbing(block_sol: Solution) -> dict[tuple[str, ...], list[str]]:
    """The combined estimates grouped by what each absorbs (its own ``absorbs``)."""
    groups: dict[tuple[str, ...], list[str]] = {}
    for p in block_sol.parameters:
        if p.status is Status.COMBINED and p.absorbs:
            groups.setdefault(tuple(p.absorbs), []).append(p.name)
    return groups


def not_determined(block_sol: Solution) -> list[str]:
    """Base parameters (orientation, pa, pb) neither estimated nor part of an estimated tied
    parameter (pb13 covers pb1 and pb3)."""
    est = [p.name for p in block_sol.parameters if p.status.has_value]

    def covered(name: str) -> bool:
        return any(e == name or (e[:2] == name[:2] and e[2:].isdigit() and name[2:] in e[2:])
                   for e in est)

    return [p.name for p in block_sol.parameters if p.status is Status.NOT_ESTIMABLE
            and (p.name in DATUM_LIKE or p.name[:2] in ("pa", "pb"))
            and not covered(p.name)]
