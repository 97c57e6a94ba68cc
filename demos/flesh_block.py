# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # A loaded block of flesh
#
# This demo illustrates how to:
#
# - make a tetrahedral mesh of a block and a Neo-Hookean flesh model on it,
# - hold its bottom and push one node of its top,
# - solve the quasi-static equilibrium and read the displacement.
#
# Run it with `python demos/flesh_block.py` (a second or two; the first run also compiles
# the forms).

# %%
import numpy as np

from fenics_face import FleshModel, Material, QuasiStaticSolver, box_tet_mesh

# %% [markdown]
# A 4 x 4 x 2 cm block of 8 x 8 x 4 hexahedra, 6 tets each (all lengths in metres), of the
# paper's flesh: Young's modulus 60 kPa, Poisson's ratio 0.4.

# %%
points, tets = box_tet_mesh(((0.0, 0.0, 0.0), (0.04, 0.04, 0.02)), (8, 8, 4))
model = FleshModel(points, tets, Material.uniform(len(tets), youngs_modulus=60e3, poisson_ratio=0.4))

# %% [markdown]
# The bottom face is held (it sits on the skull); a point force of 0.2 N pushes the node at
# the centre of the top face down and 0.05 N sideways. Forces go to the solver as a *dof
# array* (`model.to_dofs` of one (N, 3) vector per node); Newton solves to a relative
# residual of 1e-10.

# %%
bottom = np.flatnonzero(points[:, 2] < 1e-9)
centre = int(np.argmin(np.linalg.norm(points - [0.02, 0.02, 0.02], axis=1)))
forces = np.zeros_like(points)
forces[centre] = [0.05, 0.0, -0.2]                       # N
result = QuasiStaticSolver(model, bottom).solve(model.to_dofs(forces))

# %% [markdown]
# `model.to_nodal` turns the solution back into one displacement (m) per node.

# %%
u = model.to_nodal(result.u)
print(f"Newton: {result.iterations} iterations, residual {result.residual_history[-1]:.2e} N")
print(f"top centre displacement: ({', '.join(f'{1e3 * c:.3f}' for c in u[centre])}) mm; "
      f"largest: {1e3 * np.linalg.norm(u, axis=1).max():.3f} mm")
