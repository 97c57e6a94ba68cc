"""The layers of fenics_face: a module never imports from a higher layer.

The layer order is data (LAYERS, lowest first); each module belongs to the layer of the
longest prefix that names it. Every import counts, at module level or inside a function.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: package -> its folder (pyproject.toml maps fenics_face.forms to forms/)
FOLDERS = {"fenics_face": ROOT / "fenics_face", "fenics_face.forms": ROOT / "forms"}

#: lowest first; a module may import from its own layer and the layers before it
LAYERS = (
    # errors and small helpers that import nothing of fenics_face above them
    ("base", ("fenics_face.errors", "fenics_face.atomic_files", "fenics_face.mesh_identity",
              "fenics_face.typed_values", "fenics_face.presets", "fenics_face.shaded_render")),
    ("forms", ("fenics_face.forms",)),            # pure UFL: the energy and the other forms
    ("fem", ("fenics_face.fem",)),
    ("solvers", ("fenics_face.solvers",)),
    ("optimize", ("fenics_face.optimize",)),
    ("scene", ("fenics_face.scene",)),
    ("playback", ("fenics_face.playback",)),
    ("io", ("fenics_face.io",)),
    # the pipelines and what drives them: the package's own namespace, the optimization
    # pipeline, the playback of a scene's result (setup_face + play + the result file), the
    # command line and the benchmarks
    ("top", ("fenics_face", "fenics_face.pipeline", "fenics_face.playback.play_scene", "fenics_face.cli",
             "fenics_face.bench")),
)

#: (importer, imported) pairs known to run up the layers, each to be removed with its fix
PENDING: set[tuple[str, str]] = set()


def layer_of(module: str) -> int:
    """Index in LAYERS of the longest prefix naming ``module``; KeyError when none does."""
    best, best_len = None, -1
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = index, len(prefix)
    if best is None:
        raise KeyError(module)
    return best


def module_name(path: Path, package: str, folder: Path) -> str:
    parts = package.split(".") + list(path.relative_to(folder).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(source: str, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, module) of every fenics_face module ``source`` imports (relative imports resolved;
    ``from X import name`` counts as X.name, which names X's layer or the submodule's)."""
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            found += [(node.lineno, f"{target}.{alias.name}") for alias in node.names]
    return [(line, name) for line, name in found if name == "fenics_face" or name.startswith("fenics_face.")]


def upward_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    """The imports of ``source`` (the text of ``module``) from a higher layer, as messages."""
    own = layer_of(module)
    out = []
    for line, target in imported_modules(source, module, is_package):
        # "from fenics_face.x import name": the longest prefix decides (name may be a submodule)
        layer = layer_of(target)
        if layer > own and not any(target == b or target.startswith(b + ".") for a, b in PENDING if a == module):
            out.append(f"{module}:{line} imports {target} ({LAYERS[layer][0]} is above {LAYERS[own][0]})")
    return out


def _modules() -> list[tuple[Path, str]]:
    """(file, module name) of every module of the package."""
    found = []
    for package, folder in FOLDERS.items():
        for path in sorted(folder.rglob("*.py")):
            found.append((path, module_name(path, package, folder)))
    return found


def test_every_module_has_a_layer():
    modules = _modules()
    assert len(modules) > 60 and any(name.startswith("fenics_face.forms.") for _, name in modules)
    missing = []
    for _, name in modules:
        try:
            layer_of(name)
        except KeyError:
            missing.append(name)
    assert not missing, f"modules in no layer of LAYERS: {missing}"


def test_no_import_runs_up_the_layers():
    problems = []
    for path, name in _modules():
        problems += upward_imports(path.read_text(encoding="utf-8"), name, path.name == "__init__.py")
    assert not problems, "imports from a higher layer:\n" + "\n".join(problems)


@pytest.mark.parametrize("module, source, is_package, upward", [
    ("fenics_face.optimize.checkpoint", "from ..io.result_files import same_mesh\n", False, True),
    ("fenics_face.scene.obj_io", "def f():\n    from fenics_face.io import atomic_files\n", False, True),
    ("fenics_face.fem", "from ..playback import player\n", True, True),
    ("fenics_face.optimize.checkpoint", "from ..mesh_identity import same_mesh\n", False, False),
    ("fenics_face.io.report", "from ..optimize.surface_laplacian import uniform_laplacian\n", False, False),
    ("fenics_face.playback.play_scene", "from ..pipeline import setup_face\n", False, False),
    ("fenics_face.playback.player", "from .play_scene import result_file\n", False, True),
])
def test_the_check_sees_upward_imports(module, source, is_package, upward):
    """The checker itself: relative, absolute and function-level imports, packages."""
    assert bool(upward_imports(source, module, is_package)) == upward
