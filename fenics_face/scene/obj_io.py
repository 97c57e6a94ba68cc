"""Minimal Wavefront OBJ reading and writing (only ``v`` and ``f`` lines matter).

``read_obj`` returns vertices in the file's own units (the caller converts; the ICT
FaceKit files are in centimetres) and polygons as 0-based index arrays. Files ending in
``.gz`` are decompressed on the fly. Every problem is an ``InputError`` naming the file
(and the line number for malformed lines).
"""
from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np

from ..atomic_files import atomic_path
from ..errors import InputError

__all__ = ["read_obj", "triangulate", "write_obj"]


def _open_text(path: Path):
    if path.name.endswith(".gz"):
        return gzip.open(path, "rt", encoding="utf-8", errors="replace")
    return open(path, "r", encoding="utf-8", errors="replace")


def read_obj(path) -> tuple[np.ndarray, list[np.ndarray]]:
    """Read ``path`` (.obj or .obj.gz): ``(vertices (n, 3) float64, polygons)``.

    Vertices are in the file's units. Polygons are a list of int64 arrays of 0-based
    vertex indices (``f 1/2/3 ...`` takes the first index of each entry; negative
    indices count back from the latest vertex, as in the OBJ spec).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    verts: list[tuple[float, float, float]] = []
    polys: list[tuple[int, list[int]]] = []  # (line number, raw 0-based indices)
    try:
        with _open_text(path) as fh:
            for lineno, line in enumerate(fh, start=1):
                s = line.strip()
                if not s or s[0] == "#":
                    continue
                parts = s.split()
                tag = parts[0]
                if tag == "v":
                    if len(parts) < 4:
                        raise InputError(path, f"line {lineno}: a 'v' line needs 3 coordinates, got {len(parts) - 1}")
                    try:
                        xyz = (float(parts[1]), float(parts[2]), float(parts[3]))
                    except ValueError:
                        raise InputError(path, f"line {lineno}: malformed vertex coordinates "
                                               f"{' '.join(parts[1:4])!r}") from None
                    if not all(np.isfinite(xyz)):
                        raise InputError(path, f"line {lineno}: vertex has NaN or infinite coordinates")
                    verts.append(xyz)
                elif tag == "f":
                    if len(parts) < 4:
                        raise InputError(path, f"line {lineno}: a face needs at least 3 vertices, got {len(parts) - 1}")
                    idx = []
                    for entry in parts[1:]:
                        first = entry.split("/", 1)[0]
                        try:
                            k = int(first)
                        except ValueError:
                            raise InputError(path, f"line {lineno}: malformed face entry {entry!r}") from None
                        if k == 0:
                            raise InputError(path, f"line {lineno}: face index 0 is invalid (OBJ indices start at 1)")
                        if k > 0:
                            k -= 1
                        else:
                            k = len(verts) + k  # relative to the vertices read so far
                            if k < 0:
                                raise InputError(path, f"line {lineno}: relative face index {first} "
                                                       "points before the first vertex")
                        idx.append(k)
                    polys.append((lineno, idx))
                # vt, vn, g, o, s, usemtl, mtllib, ...: ignored
    except (OSError, EOFError, gzip.BadGzipFile, UnicodeError) as exc:
        raise InputError(path, f"cannot read file: {exc}") from None
    if not verts:
        raise InputError(path, "no vertices ('v' lines) found")
    n = len(verts)
    polygons = []
    for lineno, idx in polys:
        if max(idx) >= n:
            raise InputError(path, f"line {lineno}: face index {max(idx) + 1} is out of range "
                                   f"(the file has {n} vertices)")
        polygons.append(np.asarray(idx, dtype=np.int64))
    return np.asarray(verts, dtype=np.float64), polygons


def triangulate(polygons) -> np.ndarray:
    """Fan-triangulate polygons (triangles, quads, n-gons): an (m, 3) int64 array."""
    tris = []
    for p in polygons:
        p = np.asarray(p, dtype=np.int64)
        if len(p) < 3:
            raise InputError("polygons", f"a polygon needs at least 3 vertices, got {len(p)}")
        for k in range(1, len(p) - 1):
            tris.append((p[0], p[k], p[k + 1]))
    if not tris:
        return np.zeros((0, 3), dtype=np.int64)
    return np.asarray(tris, dtype=np.int64)


def write_obj(path, vertices, triangles) -> None:
    """Write vertices and triangles (0-based) as an OBJ file, atomically."""
    path = Path(path)
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(path, f"vertices must be (n, 3), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise InputError(path, "vertices contain NaN or infinite coordinates")
    if t.size and (t.ndim != 2 or t.min() < 0 or t.max() >= len(v)):
        raise InputError(path, "triangles must be an (m, k) array of indices into vertices")
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.writelines(f"v {x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in v)
            fh.writelines("f " + " ".join(str(int(i) + 1) for i in tri) + "\n" for tri in t)
