"""Writing result files atomically: a reader never sees a half-written file.

Each file is written under a temporary name in the same folder and moved into place with
``os.replace`` once complete; on any error the temporary file is removed and the old file
(if any) is left untouched.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yields a temporary path next to ``path``; on success it replaces ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; results are ordinary files
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_directory_files(folder: str | Path, comm=None):
    """Yields a temporary folder; on success every file in it is moved into ``folder``.

    For file groups that refer to each other by name (XDMF + HDF5): they are written
    with their final names in the temporary folder, then moved, the data files first.
    ``comm``: the ranks that write the files together (DOLFINx's XDMFFile): they share one
    temporary folder, and rank 0 makes it and moves the files (collective).
    """
    folder = Path(folder)
    first = comm is None or comm.rank == 0
    tmp = None
    if first:
        folder.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".partial.", dir=folder))
    if comm is not None and comm.size > 1:
        tmp = comm.bcast(tmp, root=0)
    try:
        yield tmp
        if comm is not None and comm.size > 1:
            comm.Barrier()
        if first:
            files = sorted(tmp.iterdir(), key=lambda p: p.suffix in (".xdmf", ".json"))
            for f in files:
                os.replace(f, folder / f.name)
    finally:
        if first:
            shutil.rmtree(tmp, ignore_errors=True)


def write_json(path: str | Path, data) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")


def write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
