"""The fit of the deformation parameters, in the parts :func:`postcal.fit.solve.solve` combines.

- :mod:`~postcal.fit.fitter`: the whitened tie-pair rows both methods share, and the one
  interface (:class:`~postcal.fit.fitter.Fitter`) both fitters implement;
- :mod:`~postcal.fit.selection`: which parameters to estimate, and the named parameter tables;
- :mod:`~postcal.fit.statistics`: the global test, the congruency tests of the strips and the
  reliability of the tie pairs;
- :mod:`~postcal.fit.direct`: the paper's direct fit of the tie-pair discrepancies;
- :mod:`~postcal.fit.rigorous`: the fit with the independent-model adjustment.
"""
