"""A full disk or an unwritable folder while writing a checkpoint, a GLB or an SfM file:
the previous file stays byte-identical, no temporary file is left behind, and
the error is one line naming the file (through the CLI: exit status 1).

The full disk is real as far as the writers can tell: the temporary file that
``atomic_path`` hands them is a link to ``/dev/full``, where every write fails with
ENOSPC. An unwritable folder is simulated (root ignores permissions): creating the
temporary file, or renaming it over the target, fails with EACCES.
"""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from cmr_cli.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from cmr_cli.cli import main
from cmr_cli.data.annotations import SfmAnnotations, read_sfm, write_sfm
from cmr_cli.errors import CmrError

from conftest import build_collection

pytestmark = pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")


def disk_full(monkeypatch, names: tuple[str, ...] | None = None) -> None:
    """From now on, temporary files of ``atomic_path`` (for targets named in ``names``, or
    all) are links to ``/dev/full``."""
    real_mkstemp, real_chmod = tempfile.mkstemp, os.chmod

    def mkstemp(prefix="", suffix="", dir=None, **kw):
        fd, tmp = real_mkstemp(prefix=prefix, suffix=suffix, dir=dir, **kw)
        if names is None or any(prefix.startswith(f".{n}.") for n in names):
            os.close(fd)
            os.unlink(tmp)
            os.symlink("/dev/full", tmp)
            fd = os.open(os.devnull, os.O_RDONLY)
        return fd, tmp

    def chmod(path, mode, *a, **kw):  # never chmod /dev/full through the link
        if isinstance(path, (str, os.PathLike)) and os.path.islink(path):
            return None
        return real_chmod(path, mode, *a, **kw)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    monkeypatch.setattr(os, "chmod", chmod)


def folder_unwritable(monkeypatch, where: str = "create") -> None:
    """Creating a temporary file (``where="create"``) or renaming it into place
    (``where="rename"``) fails with EACCES, as in a folder the user may not write."""
    if where == "create":
        def mkstemp(*a, **kw):
            raise PermissionError(errno.EACCES, "Permission denied")
        monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    else:
        def replace(src, dst, *a, **kw):
            raise PermissionError(errno.EACCES, "Permission denied")
        monkeypatch.setattr(os, "replace", replace)


def _leftovers(folder: Path, keep: set[str]) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


def _checkpoint(value: float) -> Checkpoint:
    return Checkpoint(model_config={"image_size": 48}, mesh={"faces": torch.zeros(1, 3)}, category={"name": "bird"},
                      options={"epochs": 1}, model={"w": torch.full((64, 64), value)}, train_state={"epoch": 1})


def _sfm(n: int, scale: float) -> SfmAnnotations:
    return SfmAnnotations(np.stack([np.eye(3)] * n), np.full(n, scale), np.zeros((n, 2)))


def _glb(path: Path, scale: float) -> None:
    from cmr_cli.export import TexturedMesh, export_mesh

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64) * scale
    export_mesh(TexturedMesh(v, np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])), path)


WRITERS = {
    "checkpoint": ("latest.pt", lambda p, k: save_checkpoint(p, _checkpoint(float(k)))),
    "glb": ("mesh.glb", lambda p, k: _glb(p, k + 1.0)),
    "sfm": ("sfm_train.mat", lambda p, k: write_sfm(p, _sfm(3, 10.0 + k))),
}


@pytest.mark.parametrize("fault", ["full", "unwritable", "rename"])
@pytest.mark.parametrize("what", list(WRITERS))
def test_failed_write_keeps_the_previous_file(tmp_path, monkeypatch, what, fault):
    name, write = WRITERS[what]
    p = tmp_path / name
    write(p, 0)
    before = p.read_bytes()
    if fault == "full":
        disk_full(monkeypatch)
    else:
        folder_unwritable(monkeypatch, "create" if fault == "unwritable" else "rename")
    with pytest.raises(CmrError) as e:
        write(p, 1)
    monkeypatch.undo()
    msg = str(e.value)
    assert msg.startswith(str(p) + ": ") and "\n" not in msg, msg
    assert ("No space left on device" if fault == "full" else "Permission denied") in msg, msg
    assert p.read_bytes() == before
    assert _leftovers(tmp_path, {name}) == []
    # ... and the file still reads.
    if what == "checkpoint":
        assert float(load_checkpoint(p).model["w"][0, 0]) == 0.0
    elif what == "sfm":
        assert read_sfm(p).scale.tolist() == [10.0] * 3


def test_cmr_sfm_on_a_full_disk(tmp_path, monkeypatch, capsys):
    c = build_collection(tmp_path, n=6)
    out = tmp_path / "sfm_train.mat"
    assert main(["sfm", str(c.ann_path)]) == 0
    before = out.read_bytes()
    capsys.readouterr()
    disk_full(monkeypatch, ("sfm_train.mat",))
    assert main(["sfm", str(c.ann_path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {out}: cannot write output (previous file left intact): No space left on device"], err
    assert out.read_bytes() == before
    assert not [q for q in tmp_path.iterdir() if ".tmp" in q.name]


def test_cmr_sfm_into_an_unwritable_folder(tmp_path, monkeypatch, capsys):
    c = build_collection(tmp_path, n=6)
    out = tmp_path / "res" / "s.mat"
    folder_unwritable(monkeypatch)
    assert main(["sfm", str(c.ann_path), "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {out}: cannot write output: Permission denied"], err
    assert not out.exists()
