#!/usr/bin/env python3
"""Cut the ICT FaceKit whole-mouth skin with separated lips (meshes/ict_lips.npz) and its stored flesh meshes.

    python meshes/make_ict_lips.py --src ../shared/data/ict-facekit     # skin + teeth + stored meshes
    python meshes/make_ict_lips.py --meshes-only                         # stored meshes from the shipped npz
    python meshes/make_ict_lips.py --src ../shared/data/ict-facekit --region face   # the whole face's

The skin is one 2-manifold patch with boundary, the lips' outside and inside:

* the face area around the mouth: the quads of ``make_ict_mouth.py``'s mouth region (the
  ellipsoid about the mouth, below the nostrils' vaults; with ``--region face`` the whole
  face area, meshes/ict_face_lips.npz with the brow, cheek and nose shapes too), and
* the ICT mouth socket (vertices 11,248-13,293, quads 11,144-13,225) cropped to the inner
  lip surface: the socket's quads within ``SOCKET_RINGS`` edge rings of the lip opening
  (ring 0 is the opening's 74 vertices, which the face and the socket share; measured, ring
  8 reaches 0.8 cm above the opening on the upper lip and 1.2 cm below it on the lower lip,
  where the socket leaves the lips for the gums and cheeks: ``ring_table``);

glued along the 74 shared lip-opening vertices (the two parts index the same ICT vertices),
cleaned up as the mouth patch is (largest edge-connected piece, one fan per vertex) and
split into triangles along each quad's better diagonal (the larger smallest angle: the fan
split makes slivers in the mouth corners' creases whose vertices lie 0.17 mm from their own
opposite edge, closer than the contact's dhat).

Rest pose: ``neutral + ALPHA * (jawOpen - neutral)``, the mouth slightly open (the neutral
lips touch and overlap by 0.14 mm). ALPHA is the smallest round value at which the rest skin
has no self-intersection and no pair of non-adjacent primitives closer than the contact's
dhat (0.2 mm), measured with ipctk (``rest_check``; the script refuses a pose that fails):

| ALPHA | self-intersection | pairs closer than 0.2 mm | where |
| --- | --- | --- | --- |
| 0 (neutral) | yes | 806 | the lips, pressed together |
| 0.05 | no | 128 | the lips |
| 0.1 | no | 20 | the lips |
| 0.15, 0.2, 0.25 | no | 2 (0.17-0.20 mm) | one in each mouth corner's crease (ICT 5702/5727, 6207/6232) |
| 0.3 | no | 0 | |

At 0.3 the lips are 2.5 mm apart at the corners and at least 5.9 mm within half the corners'
x (``lip_gap_cm``: skin vertices facing each other across the opening).

Output (compressed npz, float64, METRES): ``vertices`` (rest), ``triangles`` int32, one
array per source shape of ``SHAPES`` (the sculpt's full skin positions), the teeth
(``upper_teeth_vertices/_triangles``, ``lower_teeth_vertices/_triangles`` at rest and
``lower_teeth_<S>`` per shape) and ``source_vertex_index`` (ICT ids). The teeth are ICT's
32 closed tooth shells (vertices 17,039-21,450), split into upper and lower by whether
jawOpen moves them, cropped to the shells within ``TEETH_REACH_CM`` of the inner lip
surface; the lower teeth at rest are the neutral's moved by the rest's jaw pose: the rigid
fit of the rest blend's lower teeth (the blend of a rigid motion is not rigid; scaling
jawOpen's rotation vector and translation by ALPHA instead puts 50 skin vertices inside the
lower teeth, the fit of the blend none). The ICT
data is MIT licensed: meshes/LICENSE.ict-facekit ships with it.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
import make_ict_mouth as mouth  # noqa: E402

from fenics_face.errors import InputError  # noqa: E402
from fenics_face.scene.obj_io import read_obj, triangulate  # noqa: E402

SOCKET_VERTS = (11248, 13294)
SOCKET_QUADS = (11144, 13226)
TEETH_VERTS = (17039, 21451)
#: socket edge rings kept behind the lip opening (the inner lip surface; module docstring)
SOCKET_RINGS = 8
#: the rest pose's fraction of jawOpen (module docstring: the smallest round value that passes rest_check)
ALPHA = 0.3
#: tooth shells closer than this to the inner lip surface are kept (cm)
TEETH_REACH_CM = 0.5
#: the contact's activation distance the rest skin must keep between non-adjacent primitives (m); the whole
#: face's inner eye corners come within 0.11 mm of each other, so its scene's dhat is 0.1 mm (FACE_DHAT_M)
DHAT_M = 2e-4
FACE_DHAT_M = 1e-4
CM = 0.01
SHAPES = ("neutral", "jawOpen", "jawLeft", "mouthClose", "mouthFunnel", "mouthRollLower", "mouthLowerDown_L",
          "mouthLowerDown_R", "mouthUpperUp_L", "mouthUpperUp_R", "mouthShrugLower", "mouthShrugUpper",
          "mouthLeft", "mouthSmile_L", "mouthSmile_R", "mouthFrown_L", "mouthFrown_R")
#: the shapes of the whole face's rig beyond the mouth's (brows, cheeks, nose: they move skin outside the mouth region)
FACE_SHAPES = SHAPES + ("cheekSquint_L", "cheekSquint_R", "noseSneer_L", "noseSneer_R", "browDown_L", "browDown_R",
                        "browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R")
#: region -> (skin file, its source shapes, the rest's dhat (m), {scene: {stored mesh file: mesh size m}});
#: the face area taken is make_ict_mouth.py's region of that name (mouth: the ellipsoid about the mouth;
#: face: all of it)
REGIONS = {
    "mouth": ("ict_lips.npz", SHAPES, DHAT_M, {"ict_lips.toml": {"ict_lips_flesh_4.8mm.npz": 0.0048}}),
    "face": ("ict_face_lips.npz", FACE_SHAPES, FACE_DHAT_M,
             {"ict_face_rig.toml": {"ict_face_lips_flesh_8mm.npz": 0.008}}),
}


def socket_rings(socket_quads: np.ndarray, opening: np.ndarray, n: int) -> np.ndarray:
    """Edge-ring number of every vertex from the lip opening (0) through the socket; -1 off it."""
    import scipy.sparse as sp

    e = np.concatenate([socket_quads[:, [i, (i + 1) % 4]] for i in range(4)])
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    g = ((g + g.T) > 0).astype(np.int8)
    ring = np.full(n, -1, dtype=np.int64)
    ring[opening] = 0
    front, k = np.asarray(opening), 0
    while len(front):
        k += 1
        nb = np.unique(g[front].indices)
        front = nb[ring[nb] < 0]
        ring[front] = k
    return ring


def split_quads(points: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Triangles of quads, each split along the diagonal whose triangles have the larger smallest angle."""
    def min_angle(a, b, c):
        out = []
        for x, y, z in ((a, b, c), (b, c, a), (c, a, b)):
            u, w = points[y] - points[x], points[z] - points[x]
            cos = np.einsum("ij,ij->i", u, w) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
            out.append(np.arccos(np.clip(cos, -1.0, 1.0)))
        return np.min(out, axis=0)

    q = quads
    m02 = np.minimum(min_angle(q[:, 0], q[:, 1], q[:, 2]), min_angle(q[:, 0], q[:, 2], q[:, 3]))
    m13 = np.minimum(min_angle(q[:, 0], q[:, 1], q[:, 3]), min_angle(q[:, 1], q[:, 2], q[:, 3]))
    alt = (m13 > m02)[:, None]
    first = np.where(alt, q[:, [0, 1, 3]], q[:, [0, 1, 2]])
    second = np.where(alt, q[:, [1, 2, 3]], q[:, [0, 2, 3]])
    return np.stack([first, second], axis=1).reshape(-1, 3)


def lips_patch(neutral_cm: np.ndarray, polys: list, region: str = "mouth") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ICT ids of the patch's vertices, triangles into them, ring number per ICT vertex) of ``region``'s face area."""
    n = len(neutral_cm)
    face_q = np.asarray(polys[:mouth.FACE_QUADS], dtype=np.int64)
    sock_q = np.asarray(polys[SOCKET_QUADS[0]:SOCKET_QUADS[1]], dtype=np.int64)
    opening = np.intersect1d(np.unique(face_q), np.unique(sock_q))
    if len(opening) != 74:
        raise InputError("generic_neutral_mesh.obj.gz", f"the face and the mouth socket share {len(opening)} "
                                                        f"vertices, not the lip opening's 74")
    inside = mouth.region_vertices(neutral_cm, region)
    ring = socket_rings(sock_q, opening, n)
    near = (ring >= 0) & (ring <= SOCKET_RINGS)
    q = np.concatenate([face_q[inside[face_q].all(axis=1)], sock_q[near[sock_q].all(axis=1)]])
    for _ in range(20):
        q = mouth.largest_component(q, n)
        keep = mouth.single_fan_vertices(q, n)
        if keep.all():
            break
        q = q[keep]
    used = np.unique(q)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return used, split_quads(neutral_cm[used], remap[q]), ring


def rest_check(vertices_m: np.ndarray, triangles: np.ndarray, dhat_m: float = DHAT_M) -> dict:
    """The rest skin's contact state (ipctk): self-intersection, pairs closer than dhat, their smallest distance (m)."""
    import scipy.sparse as sp

    from fenics_face.fem.surface_contact import SurfaceContact

    c = SurfaceContact(vertices_m, triangles, sp.identity(3 * len(vertices_m), format="csr"), dhat_m=dhat_m,
                       kappa_pa=1.0)
    u = np.zeros(3 * len(vertices_m))
    pairs = c.rest_collisions()
    return {"intersects": c.has_intersections(u), "pairs_within_dhat": pairs,
            "min_distance_m": c.minimum_distance(u) if pairs else None}


def lip_gap_cm(points_cm: np.ndarray, triangles: np.ndarray, corner_x_cm: float) -> tuple[float, float]:
    """(smallest gap anywhere, smallest gap within |x| < half the corners' x) between the lips (cm):
    the distance of skin vertices facing each other across the opening (``facing_skin.facing_pairs``,
    gaps up to 3 cm)."""
    from fenics_face.scene.facing_skin import facing_pairs

    pairs = facing_pairs(points_cm, triangles, 3.0)
    d = np.linalg.norm(points_cm[pairs[:, 0]] - points_cm[pairs[:, 1]], axis=1)
    mid = (np.abs(points_cm[pairs, 0]) < 0.5 * corner_x_cm).all(axis=1)
    return float(d.min()), float(d[mid].min())


def teeth_clearance(skin_m, skin_t, teeth_m, teeth_t):
    """(skin vertices inside the teeth, crossing skin-teeth triangle pairs, smallest skin-teeth vertex distance m)."""
    from scipy.spatial import cKDTree

    from fenics_face.scene.flesh_mesh import crossing_triangles
    from fenics_face.scene.obstacle_penetration import penetration_depths

    inside = int(np.count_nonzero(penetration_depths(skin_m, teeth_m, teeth_t) > 0))
    crossing = len(crossing_triangles(skin_m, skin_t, teeth_m, teeth_t))
    return inside, crossing, float(cKDTree(teeth_m).query(skin_m)[0].min())


def teeth_shells(neutral_cm, polys, jaw_cm, keep_near_cm):
    """Closed tooth shells near the lips as ([upper triangle arrays], [lower ...]) in ICT ids."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    lo, hi = TEETH_VERTS
    tris = triangulate([p for p in polys if min(p) >= lo and max(p) < hi])
    n = len(neutral_cm)
    inc = sp.coo_matrix((np.ones(tris.size), (np.repeat(np.arange(len(tris)), 3), tris.ravel())),
                        shape=(len(tris), n)).tocsr()
    _, lab = connected_components(inc @ inc.T, directed=False)
    moved = np.linalg.norm(jaw_cm - neutral_cm, axis=1) > 1e-4
    tree = cKDTree(keep_near_cm)
    upper, lower = [], []
    for c in np.unique(lab):
        t = tris[lab == c]
        e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
        _, cnt = np.unique(e, axis=0, return_counts=True)
        vs = np.unique(t)
        if not np.all(cnt == 2) or tree.query(neutral_cm[vs])[0].min() > TEETH_REACH_CM:
            continue
        (lower if moved[vs].all() else upper).append(t)
    return upper, lower


def _compact(tri_list):
    t = np.concatenate(tri_list)
    ids = np.unique(t)
    remap = np.full(ids.max() + 1, -1, dtype=np.int64)
    remap[ids] = np.arange(len(ids))
    return ids, remap[t].astype(np.int32)


def write_lips(src: Path, out_path: Path, region: str = "mouth") -> None:
    """Cut ``region``'s skin and the teeth from the ICT data in ``src``, check the rest pose, write ``out_path``."""
    from fenics_face.scene.rigid_fit import fit_rigid

    neutral, polys = read_obj(src / "generic_neutral_mesh.obj.gz")
    shapes = {s: (neutral if s == "neutral" else mouth._load(src, s, len(neutral))) for s in REGIONS[region][1]}
    used, tris, ring = lips_patch(neutral, polys, region)
    rest_cm = neutral + ALPHA * (shapes["jawOpen"] - neutral)
    dhat = REGIONS[region][2]
    check = rest_check(rest_cm[used] * CM, tris, dhat)
    if check["intersects"] or check["pairs_within_dhat"]:
        raise InputError(f"{src}: jawOpen", f"the rest pose at ALPHA = {ALPHA} is not contact-free: {check}")
    upper, lower = teeth_shells(neutral, polys, shapes["jawOpen"], neutral[used])
    up_ids, up_t = _compact(upper)
    lo_ids, lo_t = _compact(lower)
    fit = fit_rigid(neutral[lo_ids] * CM, shapes["jawOpen"][lo_ids] * CM)
    rest_fit = fit_rigid(neutral[lo_ids] * CM, rest_cm[lo_ids] * CM)   # the rest's jaw pose
    R, t = rest_fit.rotation, rest_fit.translation
    out = {"vertices": rest_cm[used] * CM, "triangles": tris.astype(np.int32),
           "upper_teeth_vertices": neutral[up_ids] * CM, "upper_teeth_triangles": up_t,
           "lower_teeth_vertices": (neutral[lo_ids] * CM) @ R.T + t, "lower_teeth_triangles": lo_t,
           "source_vertex_index": used.astype(np.int32)}
    for s, arr in shapes.items():
        out[s] = arr[used] * CM
        out[f"lower_teeth_{s}"] = arr[lo_ids] * CM
    _save(out_path, {k: (v.astype(np.float64) if v.dtype.kind == "f" else v) for k, v in out.items()})
    corner_x = float(np.abs(rest_cm[used][ring[used] == 0, 0]).max())
    gap = lip_gap_cm(rest_cm[used], tris, corner_x)
    teeth_v = np.vstack([out["upper_teeth_vertices"], out["lower_teeth_vertices"]])
    teeth_t = np.vstack([up_t, lo_t + len(up_ids)])
    clear = teeth_clearance(out["vertices"], tris, teeth_v, teeth_t)
    print(f"{out_path}: {len(used)} vertices ({np.count_nonzero(ring[used] > 0)} of the socket's first "
          f"{SOCKET_RINGS} rings), {len(tris)} triangles, boundary loops (edges): {mouth.boundary_loops(tris)}")
    print(f"  rest = neutral + {ALPHA} (jawOpen - neutral): lip gap {gap[0] * 10:.2f} mm (smallest, at the "
          f"corners), {gap[1] * 10:.2f} mm (smallest within |x| < half the corners'); self-intersection "
          f"{check['intersects']}, pairs within dhat {dhat * 1000:.1f} mm: {check['pairs_within_dhat']}")
    print(f"  teeth: upper {len(upper)} shells ({len(up_ids)} vertices, {len(up_t)} triangles), lower "
          f"{len(lower)} shells ({len(lo_ids)} vertices, {len(lo_t)} triangles)")
    print(f"  jawOpen's lower teeth: {fit.angle_deg:.1f} deg, rigid residual at most "
          f"{fit.max_residual_m * 1000:.2f} mm; the rest's (the rigid fit of the blend's lower teeth): "
          f"{rest_fit.angle_deg:.2f} deg, residual {rest_fit.max_residual_m * 1000:.3f} mm")
    print(f"  rest skin and teeth: {clear[0]} skin vertices inside the teeth, {clear[1]} crossing triangle "
          f"pairs, closest skin vertex {clear[2] * 1000:.2f} mm from a teeth vertex")


def _save(out_path: Path, arrays: dict) -> None:
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + out_path.stem + ".", suffix=".npz", dir=out_path.parent)
    os.close(fd)
    try:
        np.savez_compressed(tmp, **arrays)
        os.chmod(tmp, 0o644)
        os.replace(tmp, out_path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", type=Path, help="folder with the ICT FaceKit .obj.gz files")
    ap.add_argument("--meshes-only", action="store_true", help="only remake the stored flesh meshes")
    ap.add_argument("--region", choices=sorted(REGIONS), default="mouth",
                    help="the face area around the mouth (default) or the whole face")
    args = ap.parse_args(argv)
    skin_file, _, _, stored = REGIONS[args.region]
    try:
        if not args.meshes_only:
            if args.src is None:
                ap.error("--src is needed to cut the skin (or give --meshes-only)")
            write_lips(args.src, HERE / skin_file, args.region)
        mouth.make_stored_meshes_of(stored)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
