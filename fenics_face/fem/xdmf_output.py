"""XDMF (+ .h5) files of a model's mesh and fields, for ParaView."""
from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import dolfinx.fem
import dolfinx.mesh
import numpy as np

from . import compat


def write_xdmf_functions(path: str | Path, mesh: dolfinx.mesh.Mesh, functions: Iterable[dolfinx.fem.Function]) -> None:
    """One XDMF (+ .h5) file with the mesh and P1 / DG0 functions, written at t = 0.

    Parameters
    ----------
    path : str or pathlib.Path
        The .xdmf file.
    mesh : dolfinx.mesh.Mesh
        The mesh.
    functions : iterable of dolfinx.fem.Function
        The fields written.
    """
    with compat.xdmf_file(mesh.comm, path) as xdmf:
        xdmf.write_mesh(mesh)
        for f in functions:
            xdmf.write_function(f, 0.0)


def write_xdmf_time_series(path: str | Path, mesh: dolfinx.mesh.Mesh, function: dolfinx.fem.Function,
                           arrays: Iterable[np.ndarray], times: Iterable[float]) -> None:
    """XDMF (+ .h5) with the mesh once and ``function`` set to each array at each time.

    Parameters
    ----------
    path : str or pathlib.Path
        The .xdmf file.
    mesh : dolfinx.mesh.Mesh
        The mesh.
    function : dolfinx.fem.Function
        The field written, overwritten with each array.
    arrays : iterable of numpy.ndarray
        Dof arrays: the owned dofs of each frame.
    times : iterable of float
        The time of each frame (s).
    """
    with compat.xdmf_file(mesh.comm, path) as xdmf:
        xdmf.write_mesh(mesh)
        for values, t in zip(arrays, times):
            compat.function_array(function)[: len(values)] = values     # dof arrays: the owned dofs
            compat.scatter_forward(function)
            xdmf.write_function(function, float(t))
