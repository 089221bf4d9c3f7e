"""Untrusted checkpoints: a pickle that would run code runs nothing; truncated,
bit-flipped, other-version and other-category files give one clear line.

(The basic truncated / tampered / version cases are in ``test_checkpoint.py``; these add
the code-execution attempt, every truncation length class, random bit flips and the CLI.)
"""

from __future__ import annotations

import os
import pickle
import random
import subprocess
import sys

import pytest
import torch

from cmr_cli.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from cmr_cli.cli import main
from cmr_cli.data import load_category
from cmr_cli.errors import CmrError
from cmr_cli.mesh import symmetric_icosphere
from cmr_cli.model import CMRNet, MeshTopology, ModelConfig

from conftest import build_collection


class MakeMarker:
    """Unpickling this calls ``os.mkdir(marker)``: a stand-in for arbitrary code."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def _evil_files(tmp_path):
    marker = tmp_path / "PWNED"
    zipped = tmp_path / "evil.pt"  # torch's zip format, the payload looking like ours
    torch.save({"format": "cmr-checkpoint", "format_version": 1, "model": {"w": torch.zeros(2)},
                "options": MakeMarker(marker)}, zipped)
    legacy = tmp_path / "evil_legacy.pt"  # a bare pickle stream
    with open(legacy, "wb") as f:
        pickle.dump({"format": "cmr-checkpoint", "x": MakeMarker(marker)}, f)
    nested = tmp_path / "evil_nested.pt"  # hidden in the model state
    torch.save({"format": "cmr-checkpoint", "format_version": 1, "model": {"w": MakeMarker(marker)}}, nested)
    return marker, [zipped, legacy, nested]


def test_code_in_a_pickle_is_never_run(tmp_path):
    marker, files = _evil_files(tmp_path)
    for p in files:
        with pytest.raises(CmrError) as e:
            load_checkpoint(p)
        msg = str(e.value)
        assert msg.startswith(str(p)) and "\n" not in msg
        assert "not a cmr checkpoint" in msg or "corrupt" in msg, msg
        assert not marker.exists(), f"loading {p.name} ran code"
    # The files really are harmful: an unrestricted load does run the code (in a child
    # process, so this test's own process never unpickles them unrestricted).
    r = subprocess.run([sys.executable, "-c", "import sys, torch; torch.load(sys.argv[1], weights_only=False)",
                        str(files[0])], capture_output=True, text=True, cwd=tmp_path,
                       env={**os.environ, "PYTHONPATH": os.path.dirname(__file__)})
    assert marker.is_dir(), r.stderr


def test_cmr_evaluate_on_a_malicious_checkpoint(tmp_path, capsys):
    c = build_collection(tmp_path / "coll", n=2)
    marker, files = _evil_files(tmp_path)
    for p in files:
        code = main(["evaluate", str(p), "--annotations", str(c.ann_path), "--images", str(c.images_dir),
                     "--device", "cpu"])
        err = capsys.readouterr().err
        assert code == 1
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and str(p) in lines[0], err
        assert not marker.exists()
    # A real process: nothing but the one line reaches stderr (torch's pickle-protocol
    # warning about such files used to leak out).
    r = subprocess.run([sys.executable, "-m", "cmr_cli", "evaluate", str(files[1]), "--annotations", str(c.ann_path),
                        "--images", str(c.images_dir), "--device", "cpu"], capture_output=True, text=True)
    assert r.returncode == 1 and r.stderr.strip().splitlines() == [
        f"error: {files[1]}: not a cmr checkpoint: it holds objects other than tensors and plain values, "
        "which are not loaded"], r.stderr
    assert not marker.exists()


def _model_checkpoint(category: str = "cub") -> Checkpoint:
    torch.manual_seed(0)
    spec = load_category(category)
    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(1), 1)
    cfg = ModelConfig(image_size=48, uv_height=8, uv_width=16, num_keypoints=spec.num_keypoints, tex_upconv=1,
                      tex_channels=8, tex_fc_layers=1, tex_convs=1)
    net = CMRNet(cfg, topo)
    return Checkpoint(model_config=cfg.to_dict(), mesh=topo.to_dict(), category=spec.to_json(),
                      options={"train": {"padding": 0.05}}, model=net.state_dict(), optimizer=None,
                      train_state={"epoch": 1, "step": 2})


@pytest.fixture(scope="module")
def small_ckpt(tmp_path_factory):
    p = tmp_path_factory.mktemp("ck") / "small.pt"
    lin = torch.nn.Linear(3, 2)
    save_checkpoint(p, Checkpoint(model_config={"image_size": 48}, mesh={"faces": torch.zeros(1, 3)},
                                  category={"name": "bird"}, options={"epochs": 1}, model=lin.state_dict(),
                                  train_state={"epoch": 1}))
    return p


def test_every_truncation_is_a_clear_error(tmp_path, small_ckpt):
    data = small_ckpt.read_bytes()
    # Every length up to 64 bytes, then every 7th length, then the last 64.
    lengths = sorted(set(range(0, 64)) | set(range(64, len(data), 7)) | set(range(len(data) - 64, len(data))))
    p = tmp_path / "t.pt"
    for n in lengths:
        p.write_bytes(data[:n])
        with pytest.raises(CmrError) as e:
            load_checkpoint(p)
        assert "\n" not in str(e.value) and str(p) in str(e.value), (n, str(e.value))


def test_bit_flips_are_caught_or_harmless(tmp_path, small_ckpt):
    """A flipped bit anywhere either gives a CmrError or (in bytes nothing reads, such as
    zip padding) loads exactly the original content."""
    good = load_checkpoint(small_ckpt)
    data = small_ckpt.read_bytes()
    rng = random.Random(7)
    p = tmp_path / "f.pt"
    refused = 0
    for _ in range(300):
        b = bytearray(data)
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
        p.write_bytes(bytes(b))
        try:
            back = load_checkpoint(p)
        except CmrError as e:
            assert "\n" not in str(e)
            refused += 1
            continue
        assert back.options == good.options and back.category == good.category
        assert all(torch.equal(back.model[k], good.model[k]) for k in good.model), i
    assert refused > 150, refused  # most bytes matter


def test_other_version_and_category_through_the_cli(tmp_path, capsys):
    c = build_collection(tmp_path / "coll", n=2)
    ck = _model_checkpoint("aeroplane")
    p = tmp_path / "plane.pt"
    save_checkpoint(p, ck)
    args = ["--annotations", str(c.ann_path), "--images", str(c.images_dir), "--device", "cpu", "--max-3d", "0"]
    assert main(["evaluate", str(p)] + args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "category" in err[0] and "aeroplane" in err[0] and "15 keypoints" in err[0], err

    raw = torch.load(p, weights_only=True)
    raw["format_version"] = 2
    raw["versions"]["cmr"] = "9.0"
    torch.save(raw, tmp_path / "v2.pt")
    assert main(["evaluate", str(tmp_path / "v2.pt")] + args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "format version 2" in err[0] and "cmr 9.0" in err[0], err

    raw = torch.load(p, weights_only=True)
    raw["format"] = "something-else"
    torch.save(raw, tmp_path / "other.pt")
    assert main(["evaluate", str(tmp_path / "other.pt")] + args) == 1
    assert "not a cmr checkpoint" in capsys.readouterr().err
