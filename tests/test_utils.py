"""Atomic writes and device selection."""

import os
import stat

import pytest

from cmr_cli.errors import CmrError
from cmr_cli.utils import atomic_path, atomic_write_text, resolve_device


def test_atomic_write_replaces_and_uses_umask_mode(tmp_path):
    p = tmp_path / "out.txt"
    old = os.umask(0o022)
    try:
        atomic_write_text(p, "one")
        atomic_write_text(p, "two")
    finally:
        os.umask(old)
    assert p.read_text() == "two"
    assert stat.S_IMODE(p.stat().st_mode) == 0o644
    assert [f.name for f in tmp_path.iterdir()] == ["out.txt"]


def test_atomic_path_failure_keeps_previous_file(tmp_path):
    p = tmp_path / "out.txt"
    p.write_text("good")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            tmp.write_text("half")
            raise RuntimeError("writer crashed")
    assert p.read_text() == "good"
    assert [f.name for f in tmp_path.iterdir()] == ["out.txt"]


def test_atomic_path_unwritable_folder_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(CmrError, match="is a file, in the way of the output folder"):
        with atomic_path(blocker / "sub" / "out.txt") as tmp:
            tmp.write_text("x")


def test_resolve_device():
    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type in ("cpu", "cuda")
    with pytest.raises(CmrError, match="unknown device"):
        resolve_device("tpu")
