#!/usr/bin/env python3
"""Write a skull surface under the ICT mouth patch, for the explicit-skull scene.

    python meshes/make_ict_skull.py        # reads meshes/ict_mouth.npz

ICT FaceKit has no skull, so this makes a simple, plausible one: a piece of a sphere
centred ``CENTRE_DEPTH_CM`` behind the mouth patch's centroid (along its mean normal),
of the radius that leaves every skin vertex at least ``MIN_GAP_CM`` in front of it, and
wide enough
(``MARGIN_DEG`` beyond the patch, seen from the centre) to reach past the patch's rim
walls. The flesh over it is thin where the skin comes closest (about ``MIN_GAP_CM``) and
thick under the lips and the nose, which stand out of the sphere. It is checked: it must
not cross the skin and must lie behind every skin vertex.

Output: ``meshes/ict_mouth_skull.npz`` with ``vertices`` (m, float64) and ``triangles``
(int32), wound with normals towards the skin (the orientation a scene's [flesh] skull
needs). Derived from ICT FaceKit data (MIT, meshes/LICENSE.ict-facekit).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
from make_ict_mouth import CM  # noqa: E402

from fenics_face.atomic_files import atomic_path  # noqa: E402
from fenics_face.errors import InputError  # noqa: E402
from fenics_face.scene.analytic_scene import shell_patch  # noqa: E402
from fenics_face.scene.flesh_mesh import crossing_triangles  # noqa: E402
from fenics_face.scene.surface_distance import SurfaceDistance  # noqa: E402

MIN_GAP_CM = 1.0
CENTRE_DEPTH_CM = 11.0
MARGIN_DEG = 10.0
RINGS = 30


def skull_under(skin_v, skin_t):
    """(vertices, triangles) of the sphere piece under the skin (m): see the module docstring."""
    fn = np.cross(skin_v[skin_t[:, 1]] - skin_v[skin_t[:, 0]], skin_v[skin_t[:, 2]] - skin_v[skin_t[:, 0]])
    axis = fn.sum(axis=0)
    axis /= np.linalg.norm(axis)
    c = skin_v.mean(axis=0) - CENTRE_DEPTH_CM * CM * axis
    dist = np.linalg.norm(skin_v - c, axis=1)
    radius = float(dist.min()) - MIN_GAP_CM * CM
    half_angle = float(np.degrees(np.arccos(np.clip((skin_v - c) @ axis / dist, -1, 1))).max()) + MARGIN_DEG
    v, t = shell_patch(radius=radius, half_angle_deg=half_angle, n=RINGS)   # about +z, normals outward
    z = np.array([0.0, 0.0, 1.0])
    k = np.cross(z, axis)
    s_, c_ = np.linalg.norm(k), float(z @ axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]]) / max(s_, 1e-300)
    Rot = np.eye(3) + s_ * K + (1 - c_) * K @ K                               # Rodrigues: +z -> axis
    return v @ Rot.T + c, t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=HERE / "ict_mouth_skull.npz")
    args = ap.parse_args(argv)
    try:
        with np.load(HERE / "ict_mouth.npz") as z:
            mv, mt = z["vertices"], z["triangles"].astype(np.int64)
        kv, kt = skull_under(mv, mt)
        if len(crossing_triangles(mv, mt, kv, kt)):
            raise InputError(args.out, "the skull made crosses the mouth skin")
        d, _, side, rim, _ = SurfaceDistance(kv, kt).query(mv)
        if np.any(rim) or np.any(side < 0) or d.min() < MIN_GAP_CM * CM:
            raise InputError(args.out, f"the skull made does not lie behind the whole mouth skin (closest "
                                       f"{d.min() / CM:.2f} cm, {np.count_nonzero(rim)} skin vertices beyond its rim)")
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    with atomic_path(args.out) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, vertices=kv.astype(np.float64), triangles=kt.astype(np.int32))
    print(f"{args.out}: {len(kv)} vertices, {len(kt)} triangles, {d.min() / CM:.2f}-{d.max() / CM:.2f} cm "
          f"behind the mouth skin (median {np.median(d) / CM:.2f} cm), {args.out.stat().st_size / 1024:.0f} KB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
