"""The finite-element layer: the flesh model (``model``: FleshModel, Material), its
displacement constraints (``constraints``), the embedded skin's sampling operator
(``skin_sampling``), per-tet geometry (``tet_geometry``), how forms are compiled
(``form_compiler``), the symmetric tangent matrix (``symmetric_matrix``), XDMF output
(``xdmf_output``), elementwise functions whose values do not depend on the
CPU (``portable_math``), and the DOLFINx 0.5.2 shims everything above goes through (``compat``)."""
