"""XDMF (+ .h5) files of a model's mesh and fields, for ParaView."""
from __future__ import annotations

from . import compat


def write_xdmf_functions(path, mesh, functions) -> None:
    """One XDMF (+ .h5) file with the mesh and P1 / DG0 functions (written at t = 0)."""
    with compat.xdmf_file(mesh.comm, path) as xdmf:
        xdmf.write_mesh(mesh)
        for f in functions:
            xdmf.write_function(f, 0.0)


def write_xdmf_time_series(path, mesh, function, arrays, times) -> None:
    """XDMF (+ .h5) with the mesh once and ``function`` set to each array at each time (s)."""
    with compat.xdmf_file(mesh.comm, path) as xdmf:
        xdmf.write_mesh(mesh)
        for values, t in zip(arrays, times):
            compat.function_array(function)[: len(values)] = values     # dof arrays: the owned dofs
            compat.scatter_forward(function)
            xdmf.write_function(function, float(t))
