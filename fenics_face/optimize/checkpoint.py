"""Checkpoints of the optimizer, so that a long run can be resumed after a crash or Ctrl-C.

The optimizer writes one checkpoint after the control-node search and one after each
outer iteration: everything the next outer iteration starts from (per target the control
nodes, the scaled forces z, the forces in N and the last equilibrium u in m, as whole
fields in an order of their own (``FleshModel.gather_dofs``), so that a run may be resumed
on another number of ranks; the per-tet mu and lambda in Pa; the previous total cost, the
progress log, the elapsed wall time, the material LM's damping, which the next material
stage starts from, and how many outer iterations in a row gained too little: ``patience``).
Resuming from it repeats exactly what the uninterrupted run would have done next.

The file is written atomically (``checkpoint.npz``), and carries a fingerprint of the
mesh, the targets and the formulation: a checkpoint of another scene or another formulation is
refused with a clear error instead of being silently continued.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..atomic_files import atomic_path
from ..errors import InputError
from ..mesh_identity import mesh_fingerprint, same_mesh

FORMAT = 2   # 2: fields in block-key order (1: DOLFINx's serial numbering)
#: each target's arrays (and ``work``, its solves' cost in the last outer iteration, which the
#: next one's rebalance of the target groups reads; 0 when an older checkpoint has none)
FIELDS = ("control_nodes", "z", "forces", "u")


@dataclass
class Checkpoint:
    outer_done: int                   # outer iterations completed (0: control search only)
    finished: bool                    # the run had stopped (status below)
    status: str
    previous_cost: float
    elapsed_seconds: float
    mu: np.ndarray                    # (tets,) Pa
    lam: np.ndarray                   # (tets,) Pa
    targets: dict                     # name -> dict(control_nodes, z, forces, u)
    progress: list
    material_damping: float = float("nan")   # the material LM's last damping (NaN: none yet)
    slow_iterations: int = 0          # the last outer iterations in a row that gained too little (patience)


def fingerprint(model, targets: dict, formulation) -> str:
    """Hash of the mesh connectivity, the displacement degree, the target positions and
    the formulation (every group's every setting, and its preset's name; degree 1 adds
    nothing). The node coordinates are compared by ``load`` within SAME_MESH_TOLERANCE_M
    instead: they are not bit-reproducible.

    Parameters
    ----------
    model : FleshModel
    targets : dict
        Target name -> (n, 3) skin positions, m.
    formulation : Formulation
        The fit (fenics_face.optimize.formulation).

    Returns
    -------
    str
        24 hex digits.
    """
    h = hashlib.sha256()
    h.update(mesh_fingerprint(model.points, model.tets).encode())   # coordinates: load(points=)
    degree = getattr(model, "degree", 1)
    if degree != 1:
        h.update(f"displacement degree {degree}".encode())
    for name in sorted(targets):
        h.update(name.encode())
        h.update(np.ascontiguousarray(targets[name], dtype=np.float64).tobytes())
    h.update(json.dumps(dataclasses.asdict(formulation), sort_keys=True, default=str).encode())
    return h.hexdigest()[:24]


def save(path: Path, key: str, cp: Checkpoint, points: np.ndarray, tets: np.ndarray) -> None:
    """Write ``cp`` atomically, with the key and the mesh (m) it belongs to."""
    arrays = {
        "format": np.array(FORMAT), "fingerprint": np.array(key),
        "outer_done": np.array(cp.outer_done), "finished": np.array(cp.finished),
        "status": np.array(cp.status), "previous_cost": np.array(cp.previous_cost),
        "elapsed_seconds": np.array(cp.elapsed_seconds), "mu": cp.mu, "lam": cp.lam,
        "target_names": np.array(list(cp.targets)), "progress": np.array(json.dumps(cp.progress)),
        "material_damping": np.array(cp.material_damping), "slow_iterations": np.array(cp.slow_iterations),
        "points": np.asarray(points, dtype=np.float64), "tets": np.asarray(tets, dtype=np.int64),
    }
    for i, t in enumerate(cp.targets.values()):
        for field in FIELDS + ("work",):
            if field in t:
                arrays[f"target{i}_{field}"] = t[field]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def target_names(path: Path) -> list[str] | None:
    """The targets a checkpoint holds (None: no file, or not one this version can read;
    ``load`` then says why)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            return [str(n) for n in f["target_names"]]
    except Exception:       # noqa: BLE001 -- absent or unreadable: load reports it
        return None


def load(path: Path, key: str, points: np.ndarray, tets: np.ndarray) -> Checkpoint | None:
    """The checkpoint at ``path`` (None if there is none); refuses one of another run
    (another key, or a mesh whose nodes differ by more than SAME_MESH_TOLERANCE_M)."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except Exception as exc:
        raise InputError(path, f"cannot be read as a checkpoint ({exc}); delete it to start afresh") from None
    if int(data.get("format", -1)) != FORMAT:
        raise InputError(path, "is not a fenics-face checkpoint of this version; delete it to start afresh")
    if str(data["fingerprint"]) != key or "points" not in data or \
            not same_mesh(data["points"], data["tets"], points, tets):
        raise InputError(path, "was written for another mesh, other targets or another formulation "
                               "(or another [flesh] degree); "
                               "delete it or run without --resume")
    names = [str(n) for n in data["target_names"]]
    targets = {n: {field: data[f"target{i}_{field}"] for field in FIELDS} for i, n in enumerate(names)}
    for i, n in enumerate(names):
        if f"target{i}_work" in data:
            targets[n]["work"] = float(data[f"target{i}_work"])
    return Checkpoint(int(data["outer_done"]), bool(data["finished"]), str(data["status"]),
                      float(data["previous_cost"]), float(data["elapsed_seconds"]),
                      data["mu"], data["lam"], targets, json.loads(str(data["progress"])),
                      float(data["material_damping"]) if "material_damping" in data else float("nan"),
                      int(data["slow_iterations"]) if "slow_iterations" in data else 0)
