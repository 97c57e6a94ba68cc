"""The atomic writes, under their old name: they live in ``fenics_face.atomic_files`` (the
lowest layer, so that scene and optimize code can write files without importing io)."""
from ..atomic_files import atomic_directory_files, atomic_path, write_json, write_text

__all__ = ["atomic_path", "atomic_directory_files", "write_json", "write_text"]
