"""Outputs that appear only when complete: write in a staging folder, rename on success.

A reader (a person, Foxglove, a script polling a folder) must never mistake a half-written
bag or summary for a finished one, whether the writer failed or was killed.
"""
from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def staging_folder(path: Path) -> Path:
    """The hidden sibling ``.NAME.partial-PID/`` in which ``path`` is written first."""
    return path.with_name(f".{path.name}.partial-{os.getpid()}")


@contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a path with ``path``'s name, in a staging folder; it becomes ``path`` on success.

    The block writes a file or a folder there (a rosbag2 folder keeps its own name inside).
    On an exception the staged output is removed and ``path`` is left as it was. A file
    replaces an existing ``path``; a folder never replaces an existing non-empty one.
    """
    final = Path(path)
    staging = staging_folder(final)
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    try:
        yield staging / final.name
        os.replace(staging / final.name, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
