"""The optimization result on disk: what playback needs, and what ParaView shows.

``result.npz`` holds, in SI units: the tet mesh (points m, tets), the displacement degree
(1: P1, 2: P2; a file without it is P1), the optimized per-tet mu and lambda (Pa), and per
target the control nodes (vertices), their forces (N) and displacements (m), plus a
fingerprint of the scene so that a result is never replayed on another scene or degree.
A scene with a jaw adds each target's jaw pose of the fitted state (``target{i}_jaw_rotation_vector_rad``,
the rotation vector r with R = exp([r]_x), and ``target{i}_jaw_translation_m``, x = R X + t for rest
points X): fitted poses (``[jaw] pose = "fitted"``) exist nowhere else, and playback reads them
(``load_result`` gives them as ``jaw_rotation_vector_rad`` and ``jaw_translation_m`` of the target);
a file without them (a scene without a jaw, or one written before) loads as before.
``result.xdmf`` holds the displacement of each target (at the vertices; for P2 DOLFINx
writes the vertex values), mu, lambda and the control nodes, and names the degree in the
displacement's name.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..atomic_files import atomic_directory_files, atomic_path
from ..errors import InputError
from ..fem import compat
from ..fem.xdmf_output import write_xdmf_functions
from ..mesh_identity import mesh_fingerprint, same_mesh


def save_result(path: Path, model, result, scene_name: str, *, mesh_size: float | None = None,
                skin_tolerance: float | None = None, skin: tuple | None = None,
                mu_start: np.ndarray | None = None) -> None:
    """Write result.npz (module docstring).

    Parameters
    ----------
    path : Path
        The file to write (atomically; rank 0 writes it).
    model : FleshModel
        The fitted model (its mesh and degree).
    result : OptimizationResult
        The fit: its material, its targets (control sites, forces, displacements, the fitted
        skin and, in a scene with a jaw, the jaw pose ``TargetOutcome.jaw``) and ``control``
        (how the control sites act: ``control_mode``, ``control_load``, ``control_radius_m``,
        so that playback drives them the same way).
    scene_name : str
        The scene's name.
    mesh_size, skin_tolerance : float, optional
        How the mesh was built (m), so that playback can rebuild the same mesh untold.
    skin : tuple, optional
        (rest positions (n, 3) m, triangles, {target: sculpted positions (n, 3) m}), so that
        ``fenics-face check`` can judge the result from its folder alone.
    mu_start : numpy.ndarray, optional
        The material the fit started from (Pa per tet).
    """
    arrays = {
        "points": model.points, "tets": model.tets, "mu": result.material.mu, "lam": result.material.lam,
        "scene_name": np.array(scene_name), "fingerprint": np.array(mesh_fingerprint(model.points, model.tets)),
        "target_names": np.array(list(result.targets)), "degree": np.array(int(model.degree)),
    }
    if mesh_size is not None:
        arrays["mesh_size_m"] = np.array(float(mesh_size))
    if skin_tolerance is not None:
        arrays["skin_tolerance_m"] = np.array(float(skin_tolerance))
    for key, value in getattr(result, "control", {}).items():
        arrays[key] = np.array(value)
    if skin is not None:
        arrays["skin_rest_m"], arrays["skin_triangles"] = np.asarray(skin[0]), np.asarray(skin[1])
    if mu_start is not None:
        arrays["mu_start_pa"] = np.asarray(mu_start)
    for i, o in enumerate(result.targets.values()):
        arrays[f"target{i}_control_nodes"] = o.control_nodes
        arrays[f"target{i}_forces_n"] = o.forces
        arrays[f"target{i}_control_displacements_m"] = o.control_displacements
        arrays[f"target{i}_vertex_displacements_m"] = model.to_nodal(o.u)
        arrays[f"target{i}_skin_m"] = o.skin_positions
        if skin is not None:
            arrays[f"target{i}_sculpt_m"] = np.asarray(skin[2][o.name])
        if getattr(o, "jaw", None) is not None:          # a scene with a jaw (module docstring)
            arrays[f"target{i}_jaw_rotation_vector_rad"] = np.asarray(o.jaw.rotation_vector, dtype=np.float64)
            arrays[f"target{i}_jaw_translation_m"] = np.asarray(o.jaw.translation, dtype=np.float64)
    if model.comm.rank != 0:
        return
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)


def result_degree(data: dict) -> int:
    """The displacement degree a loaded result was optimized with (files without one: P1)."""
    return int(data["degree"]) if "degree" in data else 1


def check_result_degree(path, data: dict, degree: int, scene_source="the scene") -> None:
    """Refuse a result optimized with another displacement degree than ``degree``."""
    made = result_degree(data)
    if made != int(degree):
        raise InputError(path, f"this result was optimized with P{made} (degree {made}) displacement, but "
                               f"{scene_source} asks for P{int(degree)}: set [flesh] degree = {made} in the "
                               f"scene, or optimize again")


def load_result(path: Path, points: np.ndarray | None = None, tets: np.ndarray | None = None,
                degree: int | None = None) -> dict:
    """Read result.npz.

    Parameters
    ----------
    path : Path
        The file.
    points, tets : numpy.ndarray, optional
        The scene's mesh (m): a result made on another mesh is refused.
    degree : int, optional
        The scene's displacement degree: a result made with another is refused.

    Returns
    -------
    dict
        The file's arrays, and ``targets``: {name: {control_nodes, forces_n,
        control_displacements_m, and those of vertex_displacements_m, skin_m, sculpt_m,
        jaw_rotation_vector_rad, jaw_translation_m the file holds}}.

    Raises
    ------
    InputError
        No file, an unreadable one, missing entries, another mesh or another degree.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no optimization result here (run `fenics-face optimize` first)")
    try:
        data = dict(np.load(path, allow_pickle=False))
    except Exception as exc:  # a truncated or foreign file
        raise InputError(path, f"not a readable result file ({exc})") from None
    needed = {"points", "tets", "mu", "lam", "fingerprint", "target_names"}
    if not needed <= set(data):
        raise InputError(path, f"missing entries {sorted(needed - set(data))}")
    if points is not None and not same_mesh(data["points"], data["tets"], points, tets):
        raise InputError(path, f"this result was made for another scene or mesh "
                               f"(scene {str(data.get('scene_name', '?'))!r})")
    if degree is not None:
        check_result_degree(path, data, degree)
    targets = {}
    for i, name in enumerate(data["target_names"]):
        targets[str(name)] = {
            "control_nodes": data[f"target{i}_control_nodes"],
            "forces_n": data[f"target{i}_forces_n"],
            "control_displacements_m": data[f"target{i}_control_displacements_m"],
        }
        for key in ("vertex_displacements_m", "skin_m", "sculpt_m", "jaw_rotation_vector_rad", "jaw_translation_m"):
            if f"target{i}_{key}" in data:
                targets[str(name)][key] = data[f"target{i}_{key}"]
    data["targets"] = targets
    return data


def write_result_xdmf(folder: Path, model, result) -> None:
    """result.xdmf/.h5: u per target (m), mu and lambda (Pa), control nodes (0/1 per target)
    (collective)."""
    functions = []
    W1 = compat.scalar_p1_space(model.mesh)
    scalar_dof_of_node = compat.original_node_to_block(model.mesh, W1, model.num_nodes)
    for name, o in result.targets.items():
        u = compat.function(model.V, f"displacement_{name}_m" if model.degree == 1
                            else f"displacement_P{model.degree}_{name}_m")
        compat.function_array(u)[: model.num_dofs] = o.u
        compat.scatter_forward(u)
        functions.append(u)
        c = compat.function(W1, f"control_nodes_{name}")
        flags = np.zeros(model.num_nodes)
        flags[o.control_nodes] = 1.0
        here = scalar_dof_of_node >= 0                  # the nodes of this rank's cells
        compat.function_array(c)[scalar_dof_of_node[here]] = flags[here]
        functions.append(c)
    model.set_material(result.material)
    functions += [model.mu, model.lam]
    with atomic_directory_files(folder, model.comm) as tmp:
        write_xdmf_functions(tmp / "result.xdmf", model.mesh, functions)
