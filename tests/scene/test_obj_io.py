"""OBJ reading/writing: formats, index rules, and a clear InputError for each bad input."""
import gzip

import numpy as np
import pytest

from fenics_face.errors import InputError
from fenics_face.scene.obj_io import read_obj, triangulate, write_obj

QUAD_OBJ = """# a unit square as one quad plus a triangle
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vn 0 0 1
f 1/1/1 2/1/1 3/1/1 4/1/1
v 2 0 0
f -3 -4 -1
"""


def write(tmp_path, text, name="m.obj"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_reads_quads_slashes_and_negative_indices(tmp_path):
    v, polys = read_obj(write(tmp_path, QUAD_OBJ))
    assert v.shape == (5, 3) and v.dtype == np.float64
    assert [list(p) for p in polys] == [[0, 1, 2, 3], [2, 1, 4]]
    tris = triangulate(polys)
    assert tris.tolist() == [[0, 1, 2], [0, 2, 3], [2, 1, 4]]


def test_reads_gzip(tmp_path):
    p = tmp_path / "m.obj.gz"
    with gzip.open(p, "wt") as fh:
        fh.write(QUAD_OBJ)
    v, polys = read_obj(p)
    assert len(v) == 5 and len(polys) == 2


def test_write_read_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(6, 3))
    t = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 0]])
    p = tmp_path / "out" / "w.obj"
    write_obj(p, v, t)
    v2, polys = read_obj(p)
    np.testing.assert_array_equal(v2, v)  # %.17g round-trips float64 exactly
    np.testing.assert_array_equal(triangulate(polys), t)
    assert [f.name for f in p.parent.iterdir()] == ["w.obj"]  # no temp files left


def test_write_obj_failure_leaves_nothing(tmp_path):
    with pytest.raises(InputError, match="NaN"):
        write_obj(tmp_path / "bad.obj", np.array([[0, 0, np.nan]] * 3), np.array([[0, 1, 2]]))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("text, problem", [
    ("f 1 2 3\n", "no vertices"),
    ("v 0 0 0\nv 1 0 nan\nv 0 1 0\n", "line 2: vertex has NaN"),
    ("v 0 0 0\nv 1 0 0\nv inf 1 0\n", "line 3: vertex has NaN or infinite"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "line 4: face index 4 is out of range"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "line 4: face index 0 is invalid"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -4\n", "line 4: relative face index -4"),
    ("v 0 0\n", "line 1: a 'v' line needs 3 coordinates"),
    ("v 0 0 zero\n", "line 1: malformed vertex coordinates"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n", "line 4: malformed face entry 'x'"),
    ("v 0 0 0\nv 1 0 0\nf 1 2\n", "line 3: a face needs at least 3 vertices"),
])
def test_bad_obj_names_file_line_and_problem(tmp_path, text, problem):
    p = write(tmp_path, text)
    with pytest.raises(InputError) as ei:
        read_obj(p)
    assert ei.value.source == str(p)
    assert problem in ei.value.problem


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="file not found") as ei:
        read_obj(tmp_path / "nope.obj")
    assert "nope.obj" in str(ei.value)


def test_corrupt_gzip(tmp_path):
    p = tmp_path / "bad.obj.gz"
    p.write_bytes(b"not gzip at all")
    with pytest.raises(InputError, match="cannot read"):
        read_obj(p)


def test_triangulate_rejects_degenerate_polygon():
    with pytest.raises(InputError, match="at least 3"):
        triangulate([np.array([0, 1])])
