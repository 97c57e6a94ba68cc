"""fenics-face: sculpted facial blendshapes turned into a physically simulated face, on
FEniCSx (DOLFINx 0.5.2).

The names a script needs are here; the layers they come from are subpackages:

    fenics_face.forms      the physics: the Neo-Hookean energy and the other forms, pure UFL
    fenics_face.fem        the flesh model, its constraints, the embedded skin (DOLFINx)
    fenics_face.solvers    Newton, the quasi-static solver, the kept factorization, LM
    fenics_face.optimize   the forward maps and the paper's optimization
    fenics_face.scene      scene files, the flesh mesher, stored meshes, OBJ files
    fenics_face.playback   dynamics, contact and weight-track playback
    fenics_face.io         result files, reports, the health check
    fenics_face.bench      the benchmarks and the scikit-fem reference

A forward solve::

    from fenics_face import FleshModel, Material, QuasiStaticSolver
    model = FleshModel(points, tets, Material.uniform(len(tets), 60e3, 0.4))
    u = QuasiStaticSolver(model, fixed_nodes).solve(model.to_dofs(forces)).u

The fit on a scene (``demos/smile.py`` walks through its steps), in the scene's
formulation (its ``[optimization]``; ``setup_face(scene, formulation)`` for another)::

    from fenics_face import load_scene, optimize_face, setup_face, write_outputs
    scene = load_scene("meshes/ict_mouth.toml")
    setup = setup_face(scene)
    result = optimize_face(setup)
    write_outputs("results", setup, result)
"""
from .errors import FenicsFaceError, InputError, SolverError
from .fem.compat import box_tet_mesh
from .fem.model import FleshModel, Material
from .fem.skin_sampling import build_sampling_operator
from .optimize.formulation import PAPER, SOUND, Formulation
from .optimize.forward_maps import FaceProblem
from .optimize.observations import SkinObservation
from .optimize.optimizer import Optimizer
from .pipeline import FaceSetup, formulation_from_scene, optimize_face, setup_face, write_outputs
from .playback.play_scene import play_scene
from .scene.scene_file import build_scene_mesh, load_scene
from .solvers.quasi_static import QuasiStaticSolver

__all__ = ["FenicsFaceError", "InputError", "SolverError", "box_tet_mesh", "FleshModel", "Material",
           "build_sampling_operator", "FaceProblem", "SkinObservation", "Formulation", "SOUND", "PAPER", "Optimizer",
           "FaceSetup", "optimize_face", "formulation_from_scene", "setup_face", "write_outputs", "play_scene",
           "build_scene_mesh", "load_scene", "QuasiStaticSolver"]
