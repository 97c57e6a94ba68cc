"""The command-line tests' scene (test helper): a small spherical cap with an analytic bump
target (``fenics_face.scene.analytic_scene``), written as shell.npz + scene.toml, and the
check of a one-line user error."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from fenics_face.cli import main
from fenics_face.scene.analytic_scene import analytic_target, shell_patch

SCENE = """name = "{name}"
[skin]
file = "shell.npz"
[targets]
Bump = "bump"
[flesh]
thickness_m = 0.01
mesh_size_m = 0.01
[nodes]
optimized_distance_m = 0.01
skin_tolerance_m = 0.005          # half the mesh size, the rule of --quick and bench scale
[objective]
normal_weight_m = 0.002
[optimization]
formulation = "paper"             # the poster's fit: point forces, free log mu and log lambda (any nu)
outer_iterations = 1
force_iterations = 2
material_iterations = 1
sparsity_rounds = 2
"""


def make_scene(folder: Path, *, name="shell", rings=6, edits=(), degenerate=None) -> Path:
    """Write shell.npz + scene.toml into ``folder``; ``edits`` are (old, new) text replacements;
    ``degenerate`` = "skin" | "target" collapses triangle 0 onto its first edge there."""
    folder.mkdir(parents=True, exist_ok=True)
    v, t = shell_patch(n=rings)
    bump = analytic_target(v)
    if degenerate is not None:
        a, b, c = t[0]
        arr = v if degenerate == "skin" else bump
        arr[c] = 0.5 * (arr[a] + arr[b])
    np.savez(folder / "shell.npz", vertices=v, triangles=t, bump=bump)
    text = SCENE.format(name=name)
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new)
    (folder / "scene.toml").write_text(text)
    return folder / "scene.toml"


def snapshot(folder: Path):
    """Every path under ``folder`` (hidden files included) with its size; None if absent."""
    if not folder.exists():
        return None
    return sorted((str(p.relative_to(folder)), p.stat().st_size) for p in folder.rglob("*"))


def user_error(capsys, argv, out: Path, *needles) -> str:
    """Run the command, expect a one-line user error naming ``needles``, and ``out`` untouched."""
    before = snapshot(out)
    capsys.readouterr()
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("fenics-face: error: "), err
    for needle in needles:
        assert str(needle) in lines[0], (needle, lines[0])
    assert snapshot(out) == before, "the output folder was changed"
    return lines[0]


def collider_sections(polar_deg=20.0, radius=0.01, press=0.003) -> str:
    """[collider] + [playback] for the shell: a sphere coming down the normal at ``polar_deg``
    from the pole (on the bump's flank), ``press`` (m) into the rest skin, and leaving; the Bump
    ramps in first (frames 1-3)."""
    a = np.radians(polar_deg)
    n = np.array([np.sin(a), 0.0, np.cos(a)])
    skin = 0.08 * n                                   # shell_patch: radius 0.08 m about the origin
    up, down = skin + n * (radius + 0.003), skin + n * (radius - press)

    def key(f, c):
        return f"[{f}, {c[0]:.6f}, {c[1]:.6f}, {c[2]:.6f}]"

    return (f"\n[collider]\nradius_m = {radius}\npath = [{key(1, up)}, {key(3, up)}, {key(6, down)}, "
            f"{key(8, down)}, {key(10, up)}]\n[playback]\nfps = 24\n[playback.weights]\nBump = [[1, 0.0], [3, 1.0]]\n")
