#!/usr/bin/env python3
"""Derive tests/data/ict_lower_teeth.npz from ICT FaceKit (MIT; LICENSE.ict-facekit here).

    python tests/data/make_ict_teeth.py --src ../shared/data/ict-facekit

Reads the neutral head and the ``jawOpen`` shape (gzip OBJ, centimetres), keeps the teeth
vertices (17,039-21,450) that ``jawOpen`` moves (the lower teeth: 2,204) and the polygons
made of them only (16 closed shells, one per tooth), and writes, in metres:
``rest`` (n, 3) the neutral's lower teeth, ``jaw_open`` (n, 3) the same vertices in
``jawOpen``, ``triangles`` (m, 3) int32 fan-triangulated polygons indexing them, and
``source_vertex_index`` (n,) their indices in the ICT head. It also prints the rigid fit of
``jaw_open`` to ``rest`` (fenics_face.scene.rigid_fit), the figure the tests check.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from fenics_face.scene.obj_io import read_obj, triangulate
from fenics_face.scene.rigid_fit import fit_rigid

TEETH = np.arange(17039, 21451)
CM = 0.01


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--src", type=Path, required=True, help="folder with the ICT FaceKit .obj.gz files")
    args = parser.parse_args()
    neutral, polygons = read_obj(args.src / "generic_neutral_mesh.obj.gz")
    jaw_open, _ = read_obj(args.src / "jawOpen.obj.gz")
    moved = TEETH[np.linalg.norm(jaw_open[TEETH] - neutral[TEETH], axis=1) > 0]
    tris = triangulate(polygons)
    tris = tris[np.isin(tris, moved).all(axis=1)]
    index = np.full(len(neutral), -1, dtype=np.int64)
    index[moved] = np.arange(len(moved))
    out = Path(__file__).with_name("ict_lower_teeth.npz")
    np.savez_compressed(out, rest=CM * neutral[moved], jaw_open=CM * jaw_open[moved],
                        triangles=index[tris].astype(np.int32), source_vertex_index=moved.astype(np.int32))
    fit = fit_rigid(CM * neutral[moved], CM * jaw_open[moved], source="jawOpen: lower teeth")
    print(f"{out}: {len(moved)} vertices, {len(tris)} triangles; rigid fit: largest residual "
          f"{100 * fit.max_residual_m:.4f} cm, RMS {100 * fit.rms_residual_m:.4f} cm, "
          f"rotation {fit.angle_deg:.2f} deg, translation {100 * fit.translation} cm")


if __name__ == "__main__":
    main()
