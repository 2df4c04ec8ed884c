"""Atomic file writes shared by the checkpoint, exporter, dataset writer, trainer and viz (torch-free).

A crash or an error mid-write leaves the old file (or nothing) in place, never half a file; and the result
gets the permissions an ordinary ``open()`` would give (``mkstemp``/``mkdtemp`` create 0600/0700 entries, which
would hide models and datasets from the service's user or a container).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def default_permissions(path: str | os.PathLike[str], directory: bool = False) -> None:
    """Give ``path`` the mode a plain ``open()`` / ``mkdir()`` would have under the current umask."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())


def atomic_write(path: str | os.PathLike[str], write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, flush it to disk, then rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        default_permissions(tmp)
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


def make_temp_dir(parent: str | os.PathLike[str], prefix: str) -> Path:
    """A hidden staging directory inside ``parent`` (renamed into place when complete), with default permissions."""
    tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    default_permissions(tmp, directory=True)
    return tmp
