"""The paper's optimization: the forward maps x(f), x(p) and their Jacobians
(``forward_maps``), the control-node search and the force / material fits (``optimizer``)
in a named formulation (``formulation``: the sound and the paper's presets), and their
parts: control loads (``control_loads``), the material parameterization
(``material_parameters``), what is compared with the sculpt (``observations``,
``normals``, ``surface_laplacian``), the tet smoothness operator (``tet_laplacian``), the
tet barriers (``tet_barrier``) and checkpoints (``checkpoint``)."""
