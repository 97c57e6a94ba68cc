"""The face as a TD looks at it: triangle surfaces rendered in 3D, shaded, side by side.

A small software renderer on matplotlib (no OpenGL, so it runs headless in CI): each
triangle is projected orthographically along the view direction, lit by a Lambert term
with an ambient part and a soft specular highlight, and drawn back to front (painter's
algorithm). Triangles facing away from the camera are drawn darker rather than culled, so
the inside of an open patch (the lips' inner surface seen through the mouth) stays
readable. Colours come either from a plain skin tone or from per-vertex values mapped
through a colour map and then shaded, so an error map reads on the shape itself.

Panels share one camera and one scale, so a sculpt and its simulation beside it are
directly comparable. Positions are in metres; axes are labelled in cm.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic_files import atomic_path

#: a neutral skin tone (linear RGB in [0, 1])
SKIN_RGB = np.array([0.86, 0.70, 0.62])
#: light direction in camera coordinates (x right, y up, z towards the viewer), normalised below
LIGHT_CAMERA = np.array([-0.35, 0.55, 0.76])


@dataclass
class Panel:
    """One shaded view: a surface, optional per-vertex values, and its title.

    Parameters
    ----------
    positions : numpy.ndarray
        Vertex positions (n, 3), m.
    triangles : numpy.ndarray
        Triangles (m, 3), indices into ``positions``.
    title : str
        The panel's title.
    values : numpy.ndarray, optional
        Per-vertex values (n,) coloured by ``cmap`` from ``vmin`` to ``vmax``; None: skin tone.
    label : str
        The colour bar's label (with the unit), when ``values`` is given.
    """

    positions: np.ndarray
    triangles: np.ndarray
    title: str
    values: np.ndarray | None = None
    label: str = ""
    cmap: str = "inferno"
    vmin: float = 0.0
    vmax: float | None = None
    extra: list = field(default_factory=list)   # more (positions, triangles, rgb) surfaces, e.g. teeth


def camera_frame(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Rows: the camera's right, up and towards-viewer axes in world coordinates.

    The world's +z faces the viewer at azimuth 0 and elevation 0 (ICT FaceKit's faces look
    along +z, up is +y); a positive azimuth turns the camera towards +x, a positive
    elevation raises it.

    Parameters
    ----------
    azimuth_deg, elevation_deg : float
        The camera's direction (degrees).

    Returns
    -------
    numpy.ndarray
        (3, 3) orthonormal, right-handed.
    """
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    towards = np.array([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])
    right = np.cross([0.0, 1.0, 0.0], towards)
    right /= np.linalg.norm(right)
    up = np.cross(towards, right)
    return np.vstack([right, up, towards])


def shade(positions: np.ndarray, triangles: np.ndarray, frame: np.ndarray,
          rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Projected triangles, their shaded colours and their draw order (back to front).

    Parameters
    ----------
    positions : numpy.ndarray
        (n, 3) m.
    triangles : numpy.ndarray
        (m, 3).
    frame : numpy.ndarray
        ``camera_frame``'s rows.
    rgb : numpy.ndarray
        Base colour per triangle (m, 3) in [0, 1].

    Returns
    -------
    polygons : numpy.ndarray
        (m, 3, 2) projected corners (cm).
    colours : numpy.ndarray
        (m, 3) shaded colours in [0, 1].
    order : numpy.ndarray
        Triangle indices, farthest first.
    """
    camera = np.asarray(positions, dtype=np.float64) @ frame.T
    corners = camera[np.asarray(triangles)]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    normals /= np.where(lengths > 0, lengths, 1.0)[:, None]
    light = LIGHT_CAMERA / np.linalg.norm(LIGHT_CAMERA)
    facing = normals[:, 2] >= 0
    n = np.where(facing[:, None], normals, -normals)       # light the side the camera sees
    diffuse = np.clip(n @ light, 0.0, 1.0)
    half = (light + np.array([0.0, 0.0, 1.0])) / np.linalg.norm(light + np.array([0.0, 0.0, 1.0]))
    specular = 0.18 * np.clip(n @ half, 0.0, 1.0) ** 24
    intensity = (0.35 + 0.65 * diffuse) * np.where(facing, 1.0, 0.55)
    colours = np.clip(rgb * intensity[:, None] + specular[:, None], 0.0, 1.0)
    order = np.argsort(corners[:, :, 2].mean(axis=1), kind="stable")
    return 100.0 * corners[:, :, :2], colours, order


def _base_colours(panel: Panel):
    """Per-triangle base colours of ``panel`` and the ScalarMappable of its values (or None)."""
    import matplotlib.cm
    import matplotlib.colors

    tris = np.asarray(panel.triangles)
    if panel.values is None:
        return np.tile(SKIN_RGB, (len(tris), 1)), None
    values = np.asarray(panel.values, dtype=np.float64)
    top = float(values.max()) if panel.vmax is None else float(panel.vmax)
    norm = matplotlib.colors.Normalize(vmin=panel.vmin, vmax=max(top, panel.vmin + 1e-12))
    mappable = matplotlib.cm.ScalarMappable(norm=norm, cmap=panel.cmap)
    return mappable.to_rgba(values[tris].mean(axis=1))[:, :3], mappable


def _draw(ax, panel: Panel, frame: np.ndarray):
    """Draw ``panel`` into ``ax``; returns its ScalarMappable or None."""
    from matplotlib.collections import PolyCollection

    rgb, mappable = _base_colours(panel)
    surfaces = [(panel.positions, panel.triangles, rgb)]
    surfaces += [(p, t, np.tile(np.asarray(c, dtype=float), (len(t), 1))) for p, t, c in panel.extra]
    polygons, colours, depths = [], [], []
    for positions, triangles, base in surfaces:
        poly, col, _ = shade(positions, triangles, frame, base)
        polygons.append(poly)
        colours.append(col)
        depths.append((np.asarray(positions) @ frame.T)[np.asarray(triangles)][:, :, 2].mean(axis=1))
    polygons, colours, depths = np.concatenate(polygons), np.concatenate(colours), np.concatenate(depths)
    order = np.argsort(depths, kind="stable")
    ax.add_collection(PolyCollection(polygons[order], facecolors=colours[order], edgecolors="none",
                                     antialiased=False))
    ax.set_title(panel.title, fontsize=10)
    ax.set_aspect("equal")
    ax.set_xlabel("cm")
    return mappable


def write_panels(path: str | Path, panels: list[Panel], *, azimuth_deg: float = 20.0,
                 elevation_deg: float = 8.0, columns: int | None = None, panel_inches: float = 4.0,
                 suptitle: str | None = None) -> None:
    """Render ``panels`` with one camera and one scale into a PNG (written atomically).

    Parameters
    ----------
    path : str or pathlib.Path
        The PNG.
    panels : list of Panel
        The views, left to right, then row by row.
    azimuth_deg, elevation_deg : float
        The camera (``camera_frame``).
    columns : int, optional
        Panels per row (default: all in one row).
    panel_inches : float
        Each panel's width and height (inches).
    suptitle : str, optional
        A title over all panels.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not panels:
        raise ValueError("write_panels needs at least one panel")
    frame = camera_frame(azimuth_deg, elevation_deg)
    columns = len(panels) if columns is None else max(1, min(columns, len(panels)))
    rows = -(-len(panels) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(panel_inches * columns, panel_inches * rows), squeeze=False)
    projected = np.concatenate([100.0 * (np.asarray(p.positions) @ frame.T)[:, :2] for p in panels])
    low, high = projected.min(axis=0), projected.max(axis=0)
    pad = 0.04 * float((high - low).max())
    for ax, panel in zip(axes.flat, panels):
        mappable = _draw(ax, panel, frame)
        ax.set_xlim(low[0] - pad, high[0] + pad)
        ax.set_ylim(low[1] - pad, high[1] + pad)
        if mappable is not None:
            fig.colorbar(mappable, ax=ax, shrink=0.75, label=panel.label)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    if suptitle:
        fig.suptitle(suptitle)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def write_sculpt_beside_simulation(path: str | Path, name: str, triangles: np.ndarray, sculpt: np.ndarray,
                                   simulated: np.ndarray, errors_cm: np.ndarray) -> None:
    """The sculpted target, the simulated skin, and the simulated skin coloured by its error (cm).

    Parameters
    ----------
    path : str or pathlib.Path
        The PNG.
    name : str
        The target's name.
    triangles : numpy.ndarray
        The skin's triangles.
    sculpt, simulated : numpy.ndarray
        Skin positions (n, 3), m.
    errors_cm : numpy.ndarray
        Distance of each simulated vertex from the sculpt (n,), cm.
    """
    errors_cm = np.asarray(errors_cm, dtype=np.float64)
    write_panels(path, [
        Panel(sculpt, triangles, f"{name}: sculpt"),
        Panel(simulated, triangles, f"{name}: simulation"),
        Panel(simulated, triangles, f"error: max {errors_cm.max():.3f} cm, mean {errors_cm.mean():.4f} cm",
              values=errors_cm, label="error (cm)", vmax=float(max(errors_cm.max(), 1e-12))),
    ])


def write_contact_sheet(path: str | Path, triangles: np.ndarray, frames: list[tuple[str, np.ndarray]], *,
                        columns: int = 4, extra: list | None = None) -> None:
    """Chosen frames of a playback as a grid of shaded faces, one camera for all (a PNG).

    Parameters
    ----------
    path : str or pathlib.Path
        The PNG.
    triangles : numpy.ndarray
        The skin's triangles.
    frames : list of (str, numpy.ndarray)
        Each frame's title (e.g. ``"frame 12, t = 0.46 s"``) and skin positions (n, 3), m.
    columns : int
        Frames per row.
    extra : list, optional
        Per frame, a list of more (positions, triangles, rgb) surfaces (the teeth), or None.
    """
    extra = [[] for _ in frames] if extra is None else extra
    write_panels(path, [Panel(x, triangles, title, extra=list(e)) for (title, x), e in zip(frames, extra)],
                 columns=columns, panel_inches=3.2)
