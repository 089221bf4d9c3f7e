"""What ``cmr predict`` / ``cmr texture-transfer`` / prediction files refuse: checkpoints
with NaN/inf weights, non-finite predictions, texture-transfer's argument checks before any
work, malformed prediction files, and ``--category cub`` for a model whose category is
named ``bird`` (tiny models and images built here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from cmr_cli.checkpoint import Checkpoint, save_checkpoint
from cmr_cli.cli import main
from cmr_cli.data.category import load_category
from cmr_cli.errors import CmrError
from cmr_cli.mesh import symmetric_icosphere
from cmr_cli.model import CMRNet, MeshTopology, ModelConfig
from cmr_cli.predict import Prediction, load_prediction, save_prediction
from cmr_cli.predict.predictor import Predictor
from cmr_cli.predict.preprocess import prepare_image
from cmr_cli.predict.transfer import category_names


def _net(category: str = "cub") -> CMRNet:
    torch.manual_seed(0)
    cfg = ModelConfig(image_size=48, uv_height=16, uv_width=32, tex_upconv=2, tex_channels=16, tex_fc_layers=1,
                      tex_convs=1, num_keypoints=load_category(category).num_keypoints)
    net = CMRNet(cfg, MeshTopology.from_symmetric_mesh(symmetric_icosphere(2)))
    with torch.no_grad():
        net.shape_predictor.pred_layer.weight.normal_(0, 0.02)
    return net.eval()


def _save(net: CMRNet, path: Path, state: dict | None = None, category: str = "cub") -> Path:
    save_checkpoint(path, Checkpoint(net.cfg.to_dict(), net.mesh.to_dict(), load_category(category).to_json(), {},
                                     state if state is not None else net.state_dict()))
    return path


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("checks")
    net = _net()
    rng = np.random.default_rng(5)
    Image.fromarray(rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)).save(d / "a.jpg", quality=95)
    Image.fromarray(rng.integers(0, 256, (50, 50, 3), dtype=np.uint8)).save(d / "b.png")
    imgs = d / "imgs"
    imgs.mkdir()
    for n in ("x.jpg", "y.jpg"):
        Image.fromarray(rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)).save(imgs / n)
    return {"dir": d, "net": net, "ckpt": _save(net, d / "m.pt"), "a": d / "a.jpg", "b": d / "b.png", "imgs": imgs}


def _err(capsys, *needles) -> str:
    e = capsys.readouterr().err.strip()
    assert len(e.splitlines()) == 1 and e.startswith("error:"), e
    assert "internal error" not in e and "Traceback" not in e, e
    for n in needles:
        assert n in e, e
    return e


def _listing(d: Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*"))


# --------------------------------------------------------------------------- NaN / inf weights

def _poisoned(assets, tmp_path, name: str, value: float, dtype=None) -> tuple[Path, str]:
    """A copy of the tiny checkpoint with one value of its 3rd float weight replaced."""
    state = {k: v.clone() for k, v in assets["net"].state_dict().items()}
    key = [k for k, v in state.items() if v.is_floating_point()][2]
    if dtype is not None:
        state[key] = state[key].to(dtype)
    state[key].view(-1)[3] = value
    return _save(assets["net"], tmp_path / name, state), key


@pytest.mark.parametrize("value,dtype", [(float("nan"), None), (float("inf"), None), (-float("inf"), None),
                                         (1e39, torch.float64)])  # finite float64, infinite as float32
def test_checkpoint_with_non_finite_weights_is_refused_at_load(tmp_path, assets, value, dtype):
    ck, key = _poisoned(assets, tmp_path, "bad.pt", value, dtype)
    with pytest.raises(CmrError) as ei:
        Predictor.load(ck, "cpu")
    assert str(ei.value) == f"{ck}: checkpoint holds NaN/inf weights: {key}"
    Predictor.load(assets["ckpt"], "cpu")  # the clean one still loads


def test_finite_weights_whose_sum_overflows_are_not_refused():
    from cmr_cli.model.load import first_non_finite as _first_non_finite

    big = torch.full((8,), 3e38)  # finite; their float32 sum is inf
    assert _first_non_finite({"w": big, "i": torch.arange(3)}) is None
    assert _first_non_finite({"w": big, "x": torch.tensor([float("inf"), -float("inf")])}) == "x"


def test_nan_checkpoint_on_the_command_line_writes_nothing(tmp_path, assets, capsys):
    ck, key = _poisoned(assets, tmp_path, "nan.pt", float("nan"))
    out = tmp_path / "out"
    out.mkdir()
    a, b = str(assets["a"]), str(assets["b"])
    assert main(["predict", a, "-o", str(out / "one.glb"), "--model", str(ck), "--device", "cpu"]) == 1
    _err(capsys, "nan.pt", "NaN/inf weights", key)
    assert main(["predict", str(assets["imgs"]), "-o", str(out / "many"), "--model", str(ck), "--device", "cpu",
                 "--json", str(out / "js")]) == 1
    _err(capsys, "nan.pt", "NaN/inf weights")
    assert main(["texture-transfer", a, b, "-o", str(out / "t.glb"), "--model", str(assets["ckpt"]),
                 "--model-b", str(ck), "--device", "cpu"]) == 1
    _err(capsys, "nan.pt", "NaN/inf weights")
    assert main(["texture-transfer", a, b, "-o", str(out / "t.glb"), "--model", str(ck), "--device", "cpu"]) == 1
    _err(capsys, "nan.pt", "NaN/inf weights")
    assert _listing(out) == []


def test_non_finite_prediction_names_the_image_and_can_be_kept_per_image(assets):
    """Finite weights can still give a non-finite output for one image: a CmrError naming
    that image (not a ValueError), raised, or kept in its place so a batch goes on."""
    pr = Predictor.load(assets["ckpt"], "cpu")
    crops = [prepare_image(p, pr.crop_size) for p in sorted(assets["imgs"].iterdir())]
    names = ["imgs/x.jpg", "imgs/y.jpg"]
    [x_alone] = pr.predict(crops[:1], names[:1])
    forward = pr.net.forward

    def poisoned(*args, **kwargs):
        out = forward(*args, **kwargs)
        out.verts[1, 0, 0] = float("nan")  # only the second image
        return out

    pr.net.forward = poisoned
    with pytest.raises(CmrError) as ei:
        pr.predict(crops, names)
    msg = str(ei.value)
    assert msg.startswith("imgs/y.jpg: ") and "verts holds NaN or infinite values" in msg and "m.pt" in msg
    got = pr.predict(crops, names, errors="keep")
    assert isinstance(got[0], Prediction) and isinstance(got[1], CmrError)
    assert np.allclose(got[0].verts, x_alone.verts, atol=1e-5) and got[0].source == "imgs/x.jpg"
    assert str(got[1]) == msg
    with pytest.raises(ValueError):
        pr.predict(crops, names, errors="ignore")


# --------------------------------------------------------------------------- texture-transfer checks

@pytest.mark.parametrize("size", ["0", "31", "-5", "2049"])
def test_texture_transfer_preview_size_is_checked_before_any_work(tmp_path, assets, capsys, monkeypatch, size):
    monkeypatch.chdir(tmp_path)
    a, b, ck = str(assets["a"]), str(assets["b"]), str(assets["ckpt"])
    # With the default names (a preview is made) and with an explicit -o and --preview.
    assert main(["texture-transfer", a, b, "--model", ck, "--preview-size", size, "--device", "cpu"]) == 1
    _err(capsys, "--preview-size", "32 and 2048", size)
    assert main(["texture-transfer", a, b, "-o", "t.glb", "--preview", "t.png", "--model", ck,
                 "--preview-size", size, "--device", "cpu"]) == 1
    _err(capsys, "--preview-size")
    # Checked before the model is even loaded.
    assert main(["texture-transfer", a, b, "-o", "t.glb", "--model", "missing.pt", "--preview-size", size]) == 1
    _err(capsys, "--preview-size")
    assert _listing(tmp_path) == []


def test_texture_transfer_refuses_folders_as_output_files_before_any_work(tmp_path, assets, capsys):
    a, b, ck = str(assets["a"]), str(assets["b"]), str(assets["ckpt"])
    (tmp_path / "pv").mkdir()
    (tmp_path / "pv" / "keep.txt").write_text("mine")
    assert main(["texture-transfer", a, b, "-o", str(tmp_path / "t.glb"), "--preview", str(tmp_path / "pv"),
                 "--model", ck, "--device", "cpu"]) == 1
    _err(capsys, "pv", "--preview names a folder")
    (tmp_path / "m.glb").mkdir()
    assert main(["texture-transfer", a, b, "-o", str(tmp_path / "m.glb"), "--model", ck, "--device", "cpu"]) == 1
    _err(capsys, "m.glb", "folder")
    (tmp_path / "s.png").mkdir()  # the OBJ's texture
    assert main(["texture-transfer", a, b, "-o", str(tmp_path / "s.obj"), "--model", ck, "--device", "cpu"]) == 1
    _err(capsys, "s.png", "folder")
    assert _listing(tmp_path) == ["m.glb", "pv", "pv/keep.txt", "s.png"]
    assert (tmp_path / "pv" / "keep.txt").read_text() == "mine"
    # A valid preview size and file still work.
    assert main(["texture-transfer", a, b, "-o", str(tmp_path / "t.npz"), "--preview", str(tmp_path / "t.png"),
                 "--preview-size", "32", "--model", ck, "--device", "cpu"]) == 0
    assert Image.open(tmp_path / "t.png").width == 5 * 32 + 4 * 4  # five 32-pixel panels
    assert load_prediction(tmp_path / "t.npz").texture_mode == "transferred"


# --------------------------------------------------------------------------- --category cub

def test_category_accepts_the_spec_key_and_its_name(tmp_path, assets, capsys):
    from cmr_cli.predict.transfer import check_compatible

    assert category_names("cub") == {"cub", "bird"} and category_names("Bird") == {"bird"}
    assert category_names("aeroplane") == {"aeroplane"}
    a, b, ck = str(assets["a"]), str(assets["b"]), str(assets["ckpt"])
    # What a user types after reading the model card: the spec key.
    assert main(["texture-transfer", a, b, "--model", ck, "--category", "cub", "-o", str(tmp_path / "c.npz"),
                 "--device", "cpu"]) == 0
    assert load_prediction(tmp_path / "c.npz").category == "bird"
    capsys.readouterr()  # what the first transfer said (e.g. that GrabCut found nothing in a noise image)
    pr = Predictor.load(assets["ckpt"], "cpu")
    for c in ("CUB", "bird", "Bird"):
        check_compatible(pr, pr, c)
    for c in ("aeroplane", "cubs", "birds"):
        with pytest.raises(CmrError, match=f"category 'bird', not {c!r}"):
            check_compatible(pr, pr, c)
    assert main(["texture-transfer", a, b, "--model", ck, "--category", "car", "-o", str(tmp_path / "no.npz"),
                 "--device", "cpu"]) == 1
    _err(capsys, "m.pt", "category 'bird', not 'car'")
    plane = Predictor.load(_save(_net("aeroplane"), tmp_path / "plane.pt", category="aeroplane"), "cpu")
    with pytest.raises(CmrError, match="plane.pt: checkpoint is a model of category 'aeroplane', not 'cub'"):
        check_compatible(plane, plane, "cub")
    check_compatible(plane, plane, "aeroplane")
    assert not (tmp_path / "no.npz").exists()


# --------------------------------------------------------------------------- malformed prediction files

@pytest.fixture(scope="module")
def good_npz(assets):
    pr = Predictor.load(assets["ckpt"], "cpu")
    [p] = pr.predict([prepare_image(assets["a"], pr.crop_size)], ["a.jpg"])
    return dict(np.load(save_prediction(p, assets["dir"] / "good.npz"), allow_pickle=False))


def _nan_at(a, idx, v=np.nan):
    a = np.array(a, np.float32)
    a[idx] = v
    return a


BAD = {
    "uv_image": [(np.zeros((3, 0, 4), np.float32), "uv_image must be (3, H, W) with H, W >= 1"),
                 (np.zeros((3, 4, 0), np.float32), "uv_image must be (3, H, W) with H, W >= 1"),
                 (np.zeros((4, 4), np.float32), "uv_image must be (3, H, W)"),
                 (lambda z: _nan_at(z["uv_image"], (1, 2, 3)), "uv_image holds NaN or infinite")],
    "face_uvs": [(lambda z: _nan_at(z["face_uvs"], (0, 0, 0)), "face_uvs holds NaN or infinite"),
                 (lambda z: _nan_at(z["face_uvs"], (5, 1, 1), np.inf), "face_uvs holds NaN or infinite"),
                 (lambda z: z["face_uvs"][:-1], "face_uvs must be")],
    "mean_verts": [(lambda z: _nan_at(z["mean_verts"], (2, 1), -np.inf), "mean_verts holds NaN or infinite"),
                   (lambda z: z["mean_verts"][:-1], "mean_verts must be")],
    "verts": [(np.zeros((0, 3), np.float32), "verts must be (V, 3) with V >= 1"),
              (np.float32(1.0), "verts must be (V, 3)")],
    "faces": [(np.zeros((0, 3), np.int64), "faces must be (F, 3) with F >= 1"),
              (lambda z: z["faces"] + 0.5, "faces must be whole vertex indices"),
              (lambda z: z["faces"].astype(np.float64) * np.nan, "faces must be whole vertex indices"),
              (lambda z: z["faces"] + 10 ** 6, "faces index vertices outside the mesh")],
    "kp2d": [(lambda z: _nan_at(z["kp2d"], (0, 0)), "kp2d holds NaN or infinite")],
    "kp3d": [(lambda z: _nan_at(z["kp3d"], (0, 2), np.inf), "kp3d holds NaN or infinite")],
    "cam": [(lambda z: _nan_at(z["cam"], 0), "cam holds NaN or infinite")],
    "crop": [(np.array([0.0, 0.0, 0.0]), "crop side L must be positive"),
             (np.array([0.0, np.nan, 10.0]), "crop holds NaN or infinite")],
}
CASES = [(k, i) for k, v in BAD.items() for i in range(len(v))]


@pytest.mark.parametrize("key,i", CASES, ids=[f"{k}-{i}" for k, i in CASES])
def test_malformed_prediction_file_is_a_cmr_error_naming_the_file(tmp_path, good_npz, key, i):
    value, needle = BAD[key][i]
    z = dict(good_npz)
    z[key] = value(good_npz) if callable(value) else value
    f = tmp_path / f"bad_{key}.npz"
    np.savez(f, **z)
    with pytest.raises(CmrError) as ei:
        load_prediction(f)
    msg = str(ei.value)
    assert msg.startswith(f"{f}: malformed prediction file: ") and needle in msg, msg
    assert "\n" not in msg


def test_good_file_still_loads_and_malformed_one_exports_nothing(tmp_path, assets, good_npz, capsys):
    np.savez(tmp_path / "ok.npz", **good_npz)
    p = load_prediction(tmp_path / "ok.npz")
    assert p.uv_image.shape == (3, 16, 32) and np.all(np.isfinite(p.face_uvs))
    for key, value in (("uv_image", np.zeros((3, 0, 4), np.float32)),
                       ("face_uvs", _nan_at(good_npz["face_uvs"], (0, 0, 0)))):
        np.savez(tmp_path / "bad.npz", **{**good_npz, key: value})
        assert main(["export", str(tmp_path / "bad.npz"), "-o", str(tmp_path / "bad.glb")]) == 1
        _err(capsys, "bad.npz", key)
        assert not (tmp_path / "bad.glb").exists()


def test_folder_run_skips_an_image_without_a_valid_prediction(tmp_path, monkeypatch, capsys):
    """A model that gives NaN for one image of a folder: that image is named in the summary
    and skipped, the others are written, exit status 1."""
    import numpy as np
    from PIL import Image

    from cmr_cli.cli import main
    from cmr_cli.predict import predictor as prm

    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_predict import _save, _tiny_net

    model = _save(_tiny_net(), tmp_path / "tiny.pt")
    src = tmp_path / "imgs"
    src.mkdir()
    for i, c in enumerate([(200, 30, 30), (30, 200, 30), (30, 30, 200)]):
        Image.new("RGB", (64, 64), c).save(src / f"im{i}.png")
    real = prm.Predictor.predict

    def poisoned(self, crops, sources, texture_mode="predicted", **kw):
        preds = real(self, crops, sources, texture_mode, **kw)
        for k, s in enumerate(sources):
            if s.endswith("im1.png"):
                preds[k] = prm.CmrError("the model gave no valid prediction for this image", s)
        return preds

    monkeypatch.setattr(prm.Predictor, "predict", poisoned)
    out = tmp_path / "out"
    assert main(["predict", str(src), "-o", str(out), "--model", str(model), "--format", "npz"]) == 1
    err = capsys.readouterr().err
    assert "im1.png" in err and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == ["im0.npz", "im2.npz"]
