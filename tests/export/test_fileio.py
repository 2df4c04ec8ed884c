"""Atomic writes: all or nothing, and readable by other users like any ordinary file."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from nr3d_export.fileio import atomic_write, atomic_write_bytes, make_temp_dir


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def test_written_files_and_staging_dirs_get_ordinary_permissions(tmp_path: Path, umask_022) -> None:
    out = atomic_write_bytes(tmp_path / "sub" / "model.onnx", b"abc")
    assert out.read_bytes() == b"abc"
    assert stat.S_IMODE(out.stat().st_mode) == 0o644  # not mkstemp's 0600: the service's user must read it
    d = make_temp_dir(tmp_path, ".staging-")
    assert stat.S_IMODE(d.stat().st_mode) == 0o755


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path: Path) -> None:
    target = tmp_path / "ckpt.pt"
    target.write_bytes(b"old")

    def boom(tmp: str) -> None:
        Path(tmp).write_bytes(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, boom)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.pt"]
