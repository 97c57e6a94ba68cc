"""The demos as importable modules (test helper): ``load_demo("smile").main([...])``."""
from __future__ import annotations

import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def load_demo(name: str):
    """demos/<name>.py imported as a module (the demos are scripts, not package modules)."""
    spec = importlib.util.spec_from_file_location(f"{name}_demo", REPO / "demos" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
