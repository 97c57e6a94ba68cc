#!/usr/bin/env python3
"""Cut the ICT FaceKit mouth patch used by the ``ict_mouth`` scene.

    python meshes/make_ict_mouth.py --src ../shared/data/ict-facekit --out meshes/ict_mouth.npz

Reads the ICT neutral head and the mouthSmile_L/R, mouthFrown_L/R targets (centimetres),
builds the symmetric targets ``neutral + (L - neutral) + (R - neutral)``, and cuts a patch
of the face area (vertices [0:9409], quads [0:9230]) around the mouth:

* selection: whole quads whose four vertices lie inside the ellipsoid with semi-axes
  (9, 7.5, 7.5) cm about (0, -5.5, 9) cm, minus the nose (|x| < 3 cm and y > -1 cm).
  The box matches the paper's Table 1 (13 cm); the vertex count does not quite: the
  result is 2,553 vertices in a 13.1 cm box (Table 1: 3,288 in 13 cm). The ICT mesh is
  coarser on the lower face than the paper's; a 6-7 cm sphere reaches ~3,300 vertices
  only by taking in the base of the nose (columella, nostrils, alae, ~1,000 dense
  vertices), whose overhanging surfaces cannot be enveloped by the flesh volume
  (fenics_face.flesh_mesh needs a patch that is a radial height field, apart from
  hidden curls such as the inner lips). Two boundary loops: outer rim and lip opening;
* cleanup: keep the largest edge-connected piece and drop quads that touch the rest
  only at a vertex (repeated until every vertex has a single fan), so the patch is one
  connected 2-manifold with boundary;
* the lips are not glued: the opening between them stays a boundary loop;
* quads are fan-triangulated and the vertices renumbered compactly.

Output (compressed npz, float64, METRES): vertices (n,3), triangles (m,3) int32,
smile (n,3), frown (n,3), source_vertex_index (n,) original ICT vertex ids.
The ICT data is MIT licensed; meshes/LICENSE.ict-facekit must ship with the output.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from fenics_face.errors import InputError  # noqa: E402
from fenics_face.obj_io import read_obj, triangulate  # noqa: E402

FACE_VERTS = 9409
FACE_QUADS = 9230
CENTER_CM = np.array([0.0, -5.5, 9.0])
SEMI_AXES_CM = np.array([9.0, 7.5, 7.5])
#: the nose is left out: vertices with |x| < 3 cm and y > -1 cm (columella, nostrils, alae)
NOSE_HALF_WIDTH_CM = 3.0
NOSE_BASE_Y_CM = -1.0
CM = 0.01


def _edge_key(a, b, n):
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    return lo * n + hi


def largest_component(quads: np.ndarray, n: int) -> np.ndarray:
    """Quads of the largest piece connected through shared edges."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    k = len(quads)
    e = np.stack([_edge_key(quads[:, i], quads[:, (i + 1) % 4], n) for i in range(4)], axis=1).ravel()
    owner = np.repeat(np.arange(k), 4)
    order = np.argsort(e, kind="stable")
    e, owner = e[order], owner[order]
    same = np.nonzero(e[1:] == e[:-1])[0]
    g = sp.coo_matrix((np.ones(len(same)), (owner[same], owner[same + 1])), shape=(k, k))
    _, lab = connected_components(g, directed=False)
    return quads[lab == np.bincount(lab).argmax()]


def single_fan_vertices(quads: np.ndarray, n: int) -> np.ndarray:
    """Boolean per quad: False if the quad touches a vertex whose fan is not one piece."""
    bad = np.zeros(n, dtype=bool)
    # a vertex is manifold if its incident quads form one edge-connected fan
    inc: dict[int, list[int]] = {}
    for qi, q in enumerate(quads):
        for v in q:
            inc.setdefault(int(v), []).append(qi)
    for v, qs in inc.items():
        if len(qs) == 1:
            continue
        # union-find over quads around v, joined when they share an edge through v
        nb = {}
        for qi in qs:
            q = list(quads[qi])
            i = q.index(v)
            nb[qi] = {q[(i + 1) % 4], q[(i - 1) % 4]}
        parent = {qi: qi for qi in qs}

        def find(a):
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        for a in qs:
            for b in qs:
                if a < b and nb[a] & nb[b]:
                    parent[find(a)] = find(b)
        if len({find(a) for a in qs}) > 1:
            bad[v] = True
    return ~bad[quads].any(axis=1)


def boundary_loops(tris: np.ndarray) -> list[int]:
    """Lengths (in edges) of the boundary loops of a triangle mesh."""
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    key = np.sort(e, axis=1)
    uniq, cnt = np.unique(key, axis=0, return_counts=True)
    bnd = uniq[cnt == 1]
    adj: dict[int, list[int]] = {}
    for a, b in bnd:
        adj.setdefault(int(a), []).append(int(b))
        adj.setdefault(int(b), []).append(int(a))
    seen, loops = set(), []
    for start in adj:
        if start in seen:
            continue
        stack, size = [start], 0
        seen.add(start)
        while stack:
            a = stack.pop()
            size += 1
            for b in adj[a]:
                if b not in seen:
                    seen.add(b)
                    stack.append(b)
        loops.append(size)
    return sorted(loops, reverse=True)


def cut_patch(neutral_cm: np.ndarray, quads: np.ndarray):
    fv = neutral_cm[:FACE_VERTS]
    inside = np.sum(((fv - CENTER_CM) / SEMI_AXES_CM) ** 2, axis=1) < 1.0
    inside &= ~((np.abs(fv[:, 0]) < NOSE_HALF_WIDTH_CM) & (fv[:, 1] > NOSE_BASE_Y_CM))
    q = quads[inside[quads].all(axis=1)]
    for _ in range(20):
        q = largest_component(q, FACE_VERTS)
        keep = single_fan_vertices(q, FACE_VERTS)
        if keep.all():
            break
        q = q[keep]
    used = np.unique(q)
    remap = np.full(FACE_VERTS, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    tris = triangulate(remap[q])
    return used, tris


def _load(src: Path, name: str, n: int) -> np.ndarray:
    path = src / f"{name}.obj.gz"
    v, _ = read_obj(path)
    if len(v) != n:
        raise InputError(path, f"has {len(v)} vertices, the neutral has {n} (vertex order must match)")
    return v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", type=Path, required=True, help="folder with the ICT FaceKit .obj.gz files")
    ap.add_argument("--out", type=Path, required=True, help="output .npz (metres)")
    args = ap.parse_args(argv)
    try:
        neutral, polys = read_obj(args.src / "generic_neutral_mesh.obj.gz")
        if len(polys) < FACE_QUADS or any(len(p) != 4 for p in polys[:FACE_QUADS]):
            raise InputError(args.src / "generic_neutral_mesh.obj.gz", "expected 9230 face quads first")
        quads = np.asarray(polys[:FACE_QUADS], dtype=np.int64)
        n = len(neutral)
        targets = {}
        for tname in ("Smile", "Frown"):
            L = _load(args.src, f"mouth{tname}_L", n)
            R = _load(args.src, f"mouth{tname}_R", n)
            targets[tname.lower()] = neutral + (L - neutral) + (R - neutral)
        used, tris = cut_patch(neutral, quads)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    verts = neutral[used] * CM
    out = {
        "vertices": verts.astype(np.float64),
        "triangles": tris.astype(np.int32),
        "smile": (targets["smile"][used] * CM).astype(np.float64),
        "frown": (targets["frown"][used] * CM).astype(np.float64),
        "source_vertex_index": used.astype(np.int32),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + args.out.stem + ".", suffix=".npz", dir=args.out.parent)
    os.close(fd)
    try:
        np.savez_compressed(tmp, **out)
        os.chmod(tmp, 0o644)
        os.replace(tmp, args.out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    box_cm = (verts.max(0) - verts.min(0)) / CM
    for k in ("smile", "frown"):
        d = np.linalg.norm(out[k] - verts, axis=1) / CM
        print(f"  {k}: max vertex move {d.max():.2f} cm, {np.count_nonzero(d > 0.01)} vertices move > 0.1 mm")
    print(f"{args.out}: {len(verts)} vertices, {len(tris)} triangles, box "
          f"{box_cm[0]:.1f} x {box_cm[1]:.1f} x {box_cm[2]:.1f} cm, boundary loops (edges): {boundary_loops(tris)}, "
          f"{args.out.stat().st_size / 1024:.0f} KB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
