"""The solvers: Newton's method on an energy (``newton``), the quasi-static equilibrium of
the flesh it solves (``quasi_static``), a contact energy as a term of any energy problem
(``contact_term``), the linear-response start of a solve whose held dofs jump
(``linear_start``), the kept factorization (CHOLMOD or MUMPS) and preconditioned CG
(``linear_solver``), and Levenberg-Marquardt for regularized least squares
(``levenberg_marquardt``)."""
