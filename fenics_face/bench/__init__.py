"""Benchmarks that print their figures (``fenics-face bench forward|lm|scale|stability``),
and the independent scikit-fem reference the forward benchmark and the tests compare with
(``skfem_reference``, which needs the ``test`` extra)."""
