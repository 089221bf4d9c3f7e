"""``cmr texture-transfer``: B's shape and camera with A's texture, default output names,
preview, and the category / mesh checks (tiny models built in the test)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from cmr_cli.checkpoint import Checkpoint, save_checkpoint
from cmr_cli.cli import main
from cmr_cli.data.category import load_category
from cmr_cli.mesh import symmetric_icosphere
from cmr_cli.model import CMRNet, MeshTopology, ModelConfig
from cmr_cli.predict import load_prediction
from cmr_cli.predict.predictor import Predictor
from cmr_cli.predict.preprocess import prepare_image

sys.path.insert(0, str(Path(__file__).parent))
from gltf_validate import validate, validator_missing  # noqa: E402


def _ckpt(path: Path, category: str = "cub", level: int = 2, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    spec = load_category(category)
    cfg = ModelConfig(image_size=48, uv_height=16, uv_width=32, tex_upconv=2, tex_channels=16, tex_fc_layers=1,
                      tex_convs=1, num_keypoints=spec.num_keypoints)
    net = CMRNet(cfg, MeshTopology.from_symmetric_mesh(symmetric_icosphere(level)))
    with torch.no_grad():
        net.shape_predictor.pred_layer.weight.normal_(0, 0.02)
    save_checkpoint(path, Checkpoint(cfg.to_dict(), net.mesh.to_dict(), spec.to_json(), {}, net.state_dict()))
    return path


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("tt")
    rng = np.random.default_rng(3)
    a = np.zeros((40, 60, 3), np.uint8)
    a[..., 0] = rng.integers(100, 256, (40, 60))  # reddish
    b = np.zeros((50, 50, 3), np.uint8)
    b[..., 2] = rng.integers(100, 256, (50, 50))  # bluish
    Image.fromarray(a).save(d / "a.jpg", quality=95)
    Image.fromarray(b).save(d / "b.png")
    return {"dir": d, "a": d / "a.jpg", "b": d / "b.png", "ckpt": _ckpt(d / "m.pt")}


def test_result_has_b_shape_and_a_texture(tmp_path, setup):
    out = tmp_path / "t.npz"
    assert main(["texture-transfer", str(setup["a"]), str(setup["b"]), "-o", str(out), "--model",
                 str(setup["ckpt"]), "--preview", str(tmp_path / "t.png"), "--preview-size", "64"]) == 0
    r = load_prediction(out)
    pr = Predictor.load(setup["ckpt"], "cpu")
    [a] = pr.predict([prepare_image(setup["a"], pr.crop_size)], [str(setup["a"])])
    [b] = pr.predict([prepare_image(setup["b"], pr.crop_size)], [str(setup["b"])])
    assert np.allclose(r.verts, b.verts, atol=1e-5) and np.allclose(r.cam, b.cam, atol=1e-5)
    assert np.allclose(r.kp2d, b.kp2d, atol=1e-3) and np.array_equal(r.crop, b.crop)
    assert np.allclose(r.uv_image, a.uv_image, atol=1e-5) and not np.allclose(r.uv_image, b.uv_image, atol=0.1)
    assert r.texture_mode == "transferred" and r.texture_source == str(setup["a"])
    # A's texture is red, B's blue: the result is red.
    assert r.uv_image[0].mean() > 0.3 and r.uv_image[2].mean() < 0.05
    pv = Image.open(tmp_path / "t.png")
    assert pv.width == 5 * 64 + 4 * 4


def test_default_names_in_the_current_folder(tmp_path, setup, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["texture-transfer", str(setup["a"]), str(setup["b"]), "--model", str(setup["ckpt"]),
                 "--atlas-size", "128", "--preview-size", "48"]) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "a_on_b.glb").is_file() and (tmp_path / "a_on_b.png").is_file()
    assert str(tmp_path / "a_on_b.glb") in out and str(tmp_path / "a_on_b.png") in out
    if validator_missing() is None:
        assert validate(tmp_path / "a_on_b.glb")[0]["issues"]["numErrors"] == 0


def test_category_and_mesh_checks(tmp_path, setup, capsys):
    a, b, ck = str(setup["a"]), str(setup["b"]), str(setup["ckpt"])

    def err():
        e = capsys.readouterr().err.strip()
        assert len(e.splitlines()) == 1 and e.startswith("error:"), e
        return e

    assert main(["texture-transfer", a, b, "--model", ck, "--category", "car", "-o", str(tmp_path / "x.glb")]) == 1
    assert "category 'bird'" in err()
    plane = _ckpt(tmp_path / "plane.pt", "aeroplane")
    assert main(["texture-transfer", a, b, "--model", ck, "--model-b", str(plane), "-o",
                 str(tmp_path / "x.glb")]) == 1
    assert "same category" in err()
    other_mesh = _ckpt(tmp_path / "l3.pt", "cub", level=3)
    assert main(["texture-transfer", a, b, "--model", ck, "--model-b", str(other_mesh), "-o",
                 str(tmp_path / "x.glb")]) == 1
    assert "same mesh" in err()
    assert main(["texture-transfer", a, b, "--model", ck, "-o", str(Path(b).with_suffix(".obj"))]) == 1  # b.png
    assert "overwrite an input" in err()
    assert main(["texture-transfer", a, b, "--model", ck, "-o", str(tmp_path / "s.obj"), "--preview",
                 str(tmp_path / "s.png")]) == 1
    assert "another name" in err()
    assert main(["texture-transfer", a, str(tmp_path / "missing.jpg"), "--model", ck, "-o",
                 str(tmp_path / "x.glb")]) == 1
    assert "missing.jpg" in err()
    assert not (tmp_path / "x.glb").exists()
    # Two compatible checkpoints (same category and mesh, other weights) are fine.
    other = _ckpt(tmp_path / "other.pt", "cub", seed=1)
    assert main(["texture-transfer", a, b, "--model", ck, "--model-b", str(other), "-o",
                 str(tmp_path / "y.npz")]) == 0
    r = load_prediction(tmp_path / "y.npz")
    pb = Predictor.load(other, "cpu")
    [bb] = pb.predict([prepare_image(b, pb.crop_size)], [b])
    assert np.allclose(r.verts, bb.verts, atol=1e-5)
