#!/usr/bin/env python3
"""Cut the ICT FaceKit skin patches of the shipped scenes and make their stored flesh meshes.

    python meshes/make_ict_mouth.py --src ../shared/data/ict-facekit                 # mouth patch
    python meshes/make_ict_mouth.py --src ../shared/data/ict-facekit --region face   # whole face
    python meshes/make_ict_mouth.py --meshes-only [--region mouth|face]              # meshes only

Reads the ICT neutral head and the mouthSmile_L/R, mouthFrown_L/R targets (centimetres),
builds the symmetric targets ``neutral + (L - neutral) + (R - neutral)``, cuts a patch of
the face area (vertices [0:9409], quads [0:9230]) and writes it with the targets
(``meshes/ict_mouth.npz`` or ``meshes/ict_face.npz``); then meshes the flesh of the
region's scene (``meshes/ict_mouth.toml``, ``meshes/ict_face.toml``, and for the mouth
also ``meshes/ict_mouth_skull.toml``) at each mesh size of ``STORED_MESHES`` and writes
the stored meshes those scenes list in ``[flesh] meshes`` (fenics_face.scene.shipped_mesh), so
that every machine uses the same flesh mesh. ``--meshes-only`` remakes the meshes from the
shipped skin files (no ICT data needed).

* ``mouth``, the paper's Table 1 patch: whole quads whose four vertices lie inside the
  ellipsoid with semi-axes (8.5, 7.0, 6.5) cm about (0, -5.5, 9) cm and below y = 1 cm.
  That takes in the base of the nose (columella, nostrils, alae) as the paper's Figure 1
  does; the cut at y = 1 cm lies above the nostrils' vaults, so they stay closed
  pockets rather than holes. Result: 3,369 vertices in a 12.7 cm box (Table 1: 3,288 in
  13 cm), two boundary loops: the outer rim and the lip opening;
* ``face``: the whole face area (9,409 vertices, ears and neck included); four boundary
  loops: the outer rim, the lip opening and the two eye openings;
* cleanup: keep the largest edge-connected piece and drop quads that touch the rest
  only at a vertex (repeated until every vertex has a single fan), so the patch is one
  connected 2-manifold with boundary; the lips are not glued (they touch and overlap by
  0.14 mm in the neutral, which the mesher takes as contact);
* quads are fan-triangulated and the vertices renumbered compactly.

Skin output (compressed npz, float64, METRES): vertices (n,3), triangles (m,3) int32,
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
from fenics_face.scene.obj_io import read_obj, triangulate  # noqa: E402

FACE_VERTS = 9409
FACE_QUADS = 9230
CENTER_CM = np.array([0.0, -5.5, 9.0])
SEMI_AXES_CM = np.array([8.5, 7.0, 6.5])
#: the mouth patch ends below this height (cm): under the top of the nostrils' vaults
TOP_Y_CM = 1.0
CM = 0.01
HERE = Path(__file__).resolve().parent
#: region -> (skin file, scenes whose stored meshes are made, {stored mesh file: mesh size m})
REGIONS = {
    "mouth": ("ict_mouth.npz", {
        "ict_mouth.toml": {"ict_mouth_flesh_4.8mm.npz": 0.0048, "ict_mouth_flesh_8mm.npz": 0.008},
        "ict_mouth_skull.toml": {"ict_mouth_skull_flesh_8mm.npz": 0.008},
    }),
    "face": ("ict_face.npz", {"ict_face.toml": {"ict_face_flesh_8mm.npz": 0.008}}),
}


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

        def find(a, parent=parent):   # this v's union-find (bound: find is used only within this iteration)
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


def region_vertices(neutral_cm: np.ndarray, region: str) -> np.ndarray:
    """bool (FACE_VERTS,): the face-area vertices of ``region`` ("face": all; "mouth": the ellipsoid
    about the mouth, below the nostrils' vaults)."""
    if region == "face":
        return np.ones(FACE_VERTS, dtype=bool)
    fv = neutral_cm[:FACE_VERTS]
    inside = np.sum(((fv - CENTER_CM) / SEMI_AXES_CM) ** 2, axis=1) < 1.0
    return inside & (fv[:, 1] < TOP_Y_CM)


def cut_patch(neutral_cm: np.ndarray, quads: np.ndarray, region: str = "mouth"):
    inside = region_vertices(neutral_cm, region)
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


def make_stored_meshes(region: str) -> None:
    """Mesh each scene of ``region`` at the sizes of REGIONS and write the stored meshes."""
    make_stored_meshes_of(REGIONS[region][1])


def make_stored_meshes_of(scenes: dict) -> None:
    """Mesh each scene (a TOML name in meshes/) at the sizes given, {toml: {stored file: mesh size m}},
    and write the stored meshes (each must be listed in the scene's [flesh] meshes)."""
    import dataclasses

    from fenics_face.io.mesh_report import format_counts_table
    from fenics_face.scene.scene_file import build_scene_mesh, load_scene
    from fenics_face.scene.shipped_mesh import save_flesh_mesh

    for toml, files in scenes.items():
        scene = load_scene(HERE / toml, stored_meshes=False)
        listed = {Path(m).name for m in scene_mesh_names(HERE / toml)}
        for name, size in files.items():
            if name not in listed:
                raise InputError(HERE / toml, f"[flesh] meshes does not list {name}")
            sc = dataclasses.replace(scene, mesh_size=size, skin_tolerance=max(scene.skin_tolerance, 0.5 * size))
            sm = build_scene_mesh(sc, remesh=True)
            q = sm.mesh.quality
            if not q["meets_quality_bars"]:
                raise InputError(HERE / name, f"the mesh misses the quality bars (min dihedral "
                                              f"{q['min_dihedral_deg']:.1f} deg, "
                                              f"radius ratio {q['min_radius_ratio']:.3f})")
            save_flesh_mesh(HERE / name, sm.mesh, sc.skin_vertices, sc.skin_triangles, sc.skull_surface)
            print(f"{HERE / name}: mesh size {size * 1000:.1f} mm, min dihedral {q['min_dihedral_deg']:.1f} deg, "
                  f"min radius ratio {q['min_radius_ratio']:.3f}, skin at most "
                  f"{sm.skin_outside_m.max() * 1000:.2f} mm outside, {sm.mesh_time_s:.0f} s, "
                  f"{(HERE / name).stat().st_size / 1024:.0f} KB")
            print(format_counts_table(sm.counts))


def scene_mesh_names(toml: Path) -> list[str]:
    import tomllib

    with open(toml, "rb") as fh:
        return list(tomllib.load(fh).get("flesh", {}).get("meshes", []))


def _load(src: Path, name: str, n: int) -> np.ndarray:
    path = src / f"{name}.obj.gz"
    v, _ = read_obj(path)
    if len(v) != n:
        raise InputError(path, f"has {len(v)} vertices, the neutral has {n} (vertex order must match)")
    return v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", type=Path, help="folder with the ICT FaceKit .obj.gz files")
    ap.add_argument("--region", choices=sorted(REGIONS), default="mouth", help="which patch (default: mouth)")
    ap.add_argument("--out", type=Path, default=None, help="skin output .npz (default: meshes/ict_<region>.npz)")
    ap.add_argument("--meshes-only", action="store_true", help="only remake the stored flesh meshes")
    args = ap.parse_args(argv)
    try:
        if not args.meshes_only:
            if args.src is None:
                ap.error("--src is needed to cut the patch (or give --meshes-only)")
            write_patch(args.src, args.region, args.out or HERE / REGIONS[args.region][0])
        make_stored_meshes(args.region)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def write_patch(src: Path, region: str, out_path: Path) -> None:
    neutral, polys = read_obj(src / "generic_neutral_mesh.obj.gz")
    if len(polys) < FACE_QUADS or any(len(p) != 4 for p in polys[:FACE_QUADS]):
        raise InputError(src / "generic_neutral_mesh.obj.gz", "expected 9230 face quads first")
    quads = np.asarray(polys[:FACE_QUADS], dtype=np.int64)
    n = len(neutral)
    targets = {}
    for tname in ("Smile", "Frown"):
        L = _load(src, f"mouth{tname}_L", n)
        R = _load(src, f"mouth{tname}_R", n)
        targets[tname.lower()] = neutral + (L - neutral) + (R - neutral)
    used, tris = cut_patch(neutral, quads, region)
    verts = neutral[used] * CM
    out = {
        "vertices": verts.astype(np.float64),
        "triangles": tris.astype(np.int32),
        "smile": (targets["smile"][used] * CM).astype(np.float64),
        "frown": (targets["frown"][used] * CM).astype(np.float64),
        "source_vertex_index": used.astype(np.int32),
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + out_path.stem + ".", suffix=".npz", dir=out_path.parent)
    os.close(fd)
    try:
        np.savez_compressed(tmp, **out)
        os.chmod(tmp, 0o644)
        os.replace(tmp, out_path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    box_cm = (verts.max(0) - verts.min(0)) / CM
    for k in ("smile", "frown"):
        d = np.linalg.norm(out[k] - verts, axis=1) / CM
        print(f"  {k}: max vertex move {d.max():.2f} cm, {np.count_nonzero(d > 0.01)} vertices move > 0.1 mm")
    print(f"{out_path}: {len(verts)} vertices, {len(tris)} triangles, box "
          f"{box_cm[0]:.1f} x {box_cm[1]:.1f} x {box_cm[2]:.1f} cm, boundary loops (edges): {boundary_loops(tris)}, "
          f"{out_path.stat().st_size / 1024:.0f} KB")


if __name__ == "__main__":
    sys.exit(main())
