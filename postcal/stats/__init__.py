"""Statistics: least squares, estimability, distributions, tests, variance components.

One module per topic: :mod:`~postcal.stats.normals` (normal equations and their solution),
:mod:`~postcal.stats.estimability`, :mod:`~postcal.stats.distributions` (the critical values),
:mod:`~postcal.stats.multitest`, :mod:`~postcal.stats.congruency` (the F tests),
:mod:`~postcal.stats.snooping` (data snooping, MDB, reliability), :mod:`~postcal.stats.components`
(variance components), :mod:`~postcal.stats.whitening` and :mod:`~postcal.stats.accuracy` (the
a priori accuracy of the paper).
"""
