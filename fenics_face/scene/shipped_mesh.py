"""Flesh meshes stored in files: the same mesh on every machine for a shipped scene.

gmsh's result depends on the machine (the same scene gave node counts 1.4 % apart on two;
docs/results.md), so a scene can list stored meshes (``[flesh] meshes = ["a.npz", ...]``) and
uses the one made with its settings instead of meshing. A stored mesh is an ``.npz``:

* ``points`` (N, 3) float64, metres; ``tets`` (T, 4) int32, positively oriented;
* ``skull_nodes``, ``skin_side_nodes`` (N,) bool;
* ``skin_sha256``: the fingerprint of the skin it was made under (``skin_fingerprint``:
  the vertices in metres as float64 and the triangles as int64), and ``skull_sha256``
  (of the skull surface, empty without one);
* ``settings``: JSON of what it was made from (mesh size and thickness in m, mesher,
  ``fenics_face.scene.flesh_mesh.FleshMesh.settings``) and ``quality``: JSON of its quality.

``select_stored_mesh`` picks the file whose mesh size is the scene's; a file for that
size made with another thickness or skull, or under another skin, is an error that says
so (never silently used); no file for the size means the scene is meshed.
``load_flesh_mesh`` checks everything a solver relies on: finite points, tets indexing
existing nodes with positive volumes, every node used, masks of the node count.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..atomic_files import atomic_path
from ..errors import InputError
from .flesh_mesh import FleshMesh
from .tet_quality import tet_volumes

__all__ = ["skin_fingerprint", "save_flesh_mesh", "load_flesh_mesh", "stored_settings", "select_stored_mesh"]

#: settings that must agree between a stored mesh and the scene that uses it
_SIZE_TOL = 1e-9   # m


def skin_fingerprint(vertices: np.ndarray, triangles: np.ndarray) -> str:
    """sha256 of a triangle surface: vertices (m) as float64, triangles as int64, C order.

    Parameters
    ----------
    vertices : numpy.ndarray
        Shape (n, 3), m.
    triangles : numpy.ndarray
        Shape (t, 3).

    Returns
    -------
    str
        The hex digest.
    """
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(triangles, dtype=np.int64).tobytes())
    return h.hexdigest()


def save_flesh_mesh(path: str | Path, mesh: FleshMesh, skin_vertices: np.ndarray, skin_triangles: np.ndarray,
                    skull: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """Write a flesh mesh and the fingerprints of the surfaces it was made under (atomically).

    Parameters
    ----------
    path : str or pathlib.Path
        The .npz file.
    mesh : FleshMesh
        The mesh.
    skin_vertices : numpy.ndarray
        The skin's vertices (m), shape (n, 3).
    skin_triangles : numpy.ndarray
        Its triangles, shape (t, 3).
    skull : tuple of numpy.ndarray, optional
        The skull surface (vertices m, triangles), if the mesh was made under one.
    """
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(
                fh,
                points=np.asarray(mesh.points, dtype=np.float64),
                tets=np.asarray(mesh.tets, dtype=np.int32),
                skull_nodes=np.asarray(mesh.skull_nodes, dtype=bool),
                skin_side_nodes=np.asarray(mesh.skin_side_nodes, dtype=bool),
                skin_sha256=np.array(skin_fingerprint(skin_vertices, skin_triangles)),
                skull_sha256=np.array(skin_fingerprint(*skull) if skull is not None else ""),
                settings=np.array(json.dumps(mesh.settings, sort_keys=True)),
                quality=np.array(json.dumps(mesh.quality, sort_keys=True)),
            )


def _read(path, keys=None) -> dict:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "stored flesh mesh not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            names = set(z.files)
            wanted = names if keys is None else set(keys) & names
            out = {k: z[k] for k in wanted}
    except Exception as exc:
        raise InputError(path, f"cannot read the stored flesh mesh: {exc}") from None
    need = {"points", "tets", "skull_nodes", "skin_side_nodes", "skin_sha256", "skull_sha256", "settings"}
    missing = sorted((need if keys is None else set(keys) & need) - names)
    if missing:
        raise InputError(path, f"not a stored flesh mesh: no array {missing[0]!r} (it has {', '.join(sorted(names))})")
    return out


def stored_settings(path: str | Path) -> dict:
    """The ``settings`` a stored mesh was made with (read without its arrays).

    Parameters
    ----------
    path : str or pathlib.Path
        The .npz file.

    Returns
    -------
    dict
        Holds at least mesh_size_m.

    Raises
    ------
    InputError
        The file is unreadable, or its settings are not valid JSON or lack the mesh size.
    """
    z = _read(path, ["settings"])
    try:
        s = json.loads(str(z["settings"]))
    except ValueError as exc:
        raise InputError(path, f"its settings are not valid JSON: {exc}") from None
    if not isinstance(s, dict) or not isinstance(s.get("mesh_size_m"), (int, float)):
        raise InputError(path, "its settings do not record the mesh size (mesh_size_m)")
    return s


def load_flesh_mesh(path: str | Path, skin_vertices: np.ndarray, skin_triangles: np.ndarray,
                    skull: tuple[np.ndarray, np.ndarray] | None = None) -> FleshMesh:
    """Read and check a stored mesh made under this skin (and skull).

    Parameters
    ----------
    path : str or pathlib.Path
        The .npz file.
    skin_vertices : numpy.ndarray
        The skin's vertices (m), shape (n, 3).
    skin_triangles : numpy.ndarray
        Its triangles, shape (t, 3).
    skull : tuple of numpy.ndarray, optional
        The skull surface (vertices m, triangles), if the mesh was made under one.

    Returns
    -------
    FleshMesh

    Raises
    ------
    InputError
        The file is unreadable, was made under another skin or skull, or fails a check a
        solver relies on (module docstring).
    """
    path = Path(path)
    z = _read(path)
    if str(z["skin_sha256"]) != skin_fingerprint(skin_vertices, skin_triangles):
        raise InputError(path, "was made under another skin than the scene's (the skin fingerprint differs): "
                               "regenerate it (`fenics-face mesh SCENE --out DIR` writes DIR/flesh.npz) or "
                               "remove it from [flesh] meshes")
    want_skull = skin_fingerprint(*skull) if skull is not None else ""
    if str(z["skull_sha256"]) != want_skull:
        raise InputError(path, "was made with another skull surface than the scene's: regenerate it or remove it "
                               "from [flesh] meshes")
    pts, tets = np.asarray(z["points"]), np.asarray(z["tets"])
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 4 or not np.issubdtype(pts.dtype, np.floating):
        raise InputError(path, f"points must be an (N, 3) float array of at least 4 nodes, got {pts.shape} {pts.dtype}")
    if not np.all(np.isfinite(pts)):
        raise InputError(path, f"{np.count_nonzero(~np.isfinite(pts).all(axis=1))} points are NaN or infinite")
    if tets.ndim != 2 or tets.shape[1] != 4 or len(tets) == 0 or not np.issubdtype(tets.dtype, np.integer):
        raise InputError(path, f"tets must be a (T, 4) integer array, got {tets.shape} {tets.dtype}")
    tets = tets.astype(np.int64)
    if tets.min() < 0 or tets.max() >= len(pts):
        raise InputError(path, f"tets index nodes outside [0, {len(pts) - 1}]")
    if len(np.unique(tets)) != len(pts):
        raise InputError(path, f"{len(pts) - len(np.unique(tets))} nodes belong to no tet")
    vol = tet_volumes(pts, tets)
    if np.any(vol <= 0):
        raise InputError(path, f"{np.count_nonzero(vol <= 0)} tets have zero or negative volume "
                               f"(tets must be positively oriented)")
    masks = {}
    for key in ("skull_nodes", "skin_side_nodes"):
        m = np.asarray(z[key])
        if m.dtype != bool or m.shape != (len(pts),):
            raise InputError(path, f"{key} must be a boolean array of length {len(pts)} (one per node), "
                                   f"got {m.shape} {m.dtype}")
        masks[key] = m
    if not masks["skull_nodes"].any():
        raise InputError(path, "no node is marked as a skull node (nothing would hold the flesh)")
    settings = json.loads(str(z["settings"]))
    try:
        quality = json.loads(str(z["quality"])) if "quality" in z else {}
    except ValueError:
        quality = {}
    from .tet_quality import quality_histogram, tet_quality

    q = tet_quality(pts, tets)
    q["histogram"] = quality_histogram(pts, tets)
    for key in ("peeled_boundary_slivers", "nodes_moved_for_quality"):
        if key in quality:
            q[key] = quality[key]
    return FleshMesh(points=pts.astype(np.float64), tets=tets, skull_nodes=masks["skull_nodes"], quality=q,
                     skin_side_nodes=masks["skin_side_nodes"], mesh_time_s=0.0, settings=settings)


def select_stored_mesh(paths: Iterable[str | Path], mesh_size: float, thickness: float, has_skull: bool,
                       where: str, *, lip_mesh_size: float | None = None) -> Path | None:
    """The stored mesh made at the scene's mesh size, if there is one.

    Parameters
    ----------
    paths : iterable of str or pathlib.Path
        The scene's stored meshes.
    mesh_size : float
        The scene's mesh size (m).
    thickness : float
        The scene's flesh thickness (m), compared when there is no skull.
    has_skull : bool
        Whether the scene has a skull surface.
    where : str
        What an error names (the scene key).
    lip_mesh_size : float, optional
        The scene's lip mesh size (m; None: lips not kept apart), compared with the file's.

    Returns
    -------
    pathlib.Path or None
        The file for ``mesh_size``; None when there is none (the scene is meshed).

    Raises
    ------
    InputError
        A file for that size made with another thickness, with(out) a skull, or with another
        lip mesh size.
    """
    for p in paths:
        s = stored_settings(p)
        if abs(float(s["mesh_size_m"]) - mesh_size) > _SIZE_TOL:
            continue
        if bool(s.get("skull")) != bool(has_skull):
            raise InputError(where, f"{p} was made {'with' if s.get('skull') else 'without'} a skull surface, the "
                                    f"scene has {'one' if has_skull else 'none'}: regenerate it or remove it")
        if not has_skull and abs(float(s.get("thickness_m") or 0.0) - thickness) > _SIZE_TOL:
            raise InputError(where, f"{p} was made with thickness {float(s.get('thickness_m') or 0) * 1000:.2f} mm, "
                                    f"the scene asks for {thickness * 1000:.2f} mm: regenerate it or remove it")
        made = s.get("lip_mesh_size_m")
        if (made is None) != (lip_mesh_size is None) or (made is not None and abs(made - lip_mesh_size) > _SIZE_TOL):
            def mm(x):
                return "none" if x is None else f"{x * 1000:.2f} mm"
            raise InputError(where, f"{p} was made with lip mesh size {mm(made)}, the scene asks for "
                                    f"{mm(lip_mesh_size)}: regenerate it or remove it")
        return Path(p)
    return None
