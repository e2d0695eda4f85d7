"""The records of postcal's results, one floor below the domain that builds them and the
presentation that renders them (README, "Code layout").

- :mod:`~postcal.results.records`: the statistics of a solution (parameters and their status,
  the global test, blunders, reliability, variance components, the solver), each with
  ``to_dict`` / ``from_dict``;
- :mod:`~postcal.results.control`: the data snooping of the control;
- :mod:`~postcal.results.solution`: an estimate, an F test, the solution of a strip or the
  block, the congruency of the strips;
- :mod:`~postcal.results.messages`: what a computation found unusual (typed warnings);
- :mod:`~postcal.results.adjust_result`, :mod:`~postcal.results.solve_result`: the results of
  ``postcal adjust`` and ``postcal solve``;
- :mod:`~postcal.results.report`: report.json read back into typed records.

No module here renders (:mod:`postcal.report`) or computes; they import only the core.
"""
