"""The shaded renderer: its camera, its lighting and draw order, and the PNG it writes."""
from __future__ import annotations

import numpy as np
import pytest

from fenics_face.shaded_render import SKIN_RGB, Panel, camera_frame, shade, write_panels, write_sculpt_beside_simulation

SQUARE = np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.05, 0.05, 0.0], [-0.05, 0.05, 0.0]])
SQUARE_TRIS = np.array([[0, 1, 2], [0, 2, 3]])


@pytest.mark.parametrize("azimuth, elevation", [(0.0, 0.0), (20.0, 8.0), (-75.0, 40.0)])
def test_camera_frame_is_a_right_handed_rotation(azimuth, elevation):
    F = camera_frame(azimuth, elevation)
    assert np.allclose(F @ F.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(F) == pytest.approx(1.0, abs=1e-15)
    assert F[1, 1] >= 0          # up stays up


def test_front_view_looks_along_minus_z():
    assert np.allclose(camera_frame(0.0, 0.0), np.eye(3))


def test_a_triangle_facing_the_light_is_brighter_than_one_tilted_away():
    frame = camera_frame(0.0, 0.0)
    lit = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])      # normal +z
    away = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])    # normal +x: edge-on, unlit
    _, c_lit, _ = shade(lit, np.array([[0, 1, 2]]), frame, SKIN_RGB[None])
    _, c_away, _ = shade(away, np.array([[0, 1, 2]]), frame, SKIN_RGB[None])
    assert c_lit.sum() > c_away.sum()
    assert np.all((0 <= c_lit) & (c_lit <= 1))


def test_painter_order_draws_the_far_triangle_first():
    near = SQUARE + [0.0, 0.0, 0.02]
    positions = np.vstack([near, SQUARE])
    tris = np.vstack([SQUARE_TRIS, SQUARE_TRIS + 4])          # 0, 1 near; 2, 3 far
    _, _, order = shade(positions, tris, camera_frame(0.0, 0.0), np.tile(SKIN_RGB, (4, 1)))
    assert set(order[:2]) == {2, 3} and set(order[2:]) == {0, 1}


def test_write_panels_draws_the_shaded_surface_and_leaves_no_temporary_file(tmp_path):
    import matplotlib.image

    path = tmp_path / "faces.png"
    write_panels(path, [Panel(SQUARE, SQUARE_TRIS, "a square")], azimuth_deg=0.0, elevation_deg=0.0)
    assert [p.name for p in tmp_path.iterdir()] == ["faces.png"]
    image = matplotlib.image.imread(path)[..., :3]
    h, w = image.shape[:2]
    centre = image[h // 2 - 5:h // 2 + 5, w // 2 - 5:w // 2 + 5].reshape(-1, 3)
    # the square faces the camera: its colour is the skin tone scaled by one lighting factor
    ratio = centre.mean(axis=0) / SKIN_RGB
    assert np.ptp(ratio) < 0.05 and 0.5 < ratio.mean() < 1.2


def test_sculpt_beside_simulation_writes_three_panels(tmp_path):
    errors = np.array([0.0, 0.1, 0.2, 0.3])
    path = tmp_path / "face_Smile.png"
    write_sculpt_beside_simulation(path, "Smile", SQUARE_TRIS, SQUARE, SQUARE * 1.01, errors)
    import matplotlib.image

    image = matplotlib.image.imread(path)
    assert image.shape[1] > 2.5 * image.shape[0]      # one row of three panels


def test_no_panel_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="at least one panel"):
        write_panels(tmp_path / "x.png", [])
    assert not list(tmp_path.iterdir())


def test_contact_sheet_lays_frames_out_in_rows(tmp_path):
    import matplotlib.image

    from fenics_face.shaded_render import write_contact_sheet

    frames = [(f"frame {k}", SQUARE + [0.0, 0.001 * k, 0.0]) for k in range(6)]
    teeth = [[(SQUARE * 0.5, SQUARE_TRIS, (0.95, 0.95, 0.9))] for _ in frames]
    write_contact_sheet(tmp_path / "sheet.png", SQUARE_TRIS, frames, columns=3, extra=teeth)
    image = matplotlib.image.imread(tmp_path / "sheet.png")
    assert 1.2 < image.shape[1] / image.shape[0] < 1.8          # three columns, two rows
