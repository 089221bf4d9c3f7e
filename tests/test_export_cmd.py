"""``cmr export``: the learned mean shape and shape space of a checkpoint, and saved
predictions, to GLB / OBJ / PLY.

The checkpoint is built here (no training): a small :class:`CMRNet` whose mean shape is a
deformed icosphere (so the exported vertices are a known answer) and whose shape head has
large weights (so its deformations vary across images), saved with ``save_checkpoint``
exactly as ``cmr train`` saves one. The collection is a tiny ``cmr synth`` folder.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cmr_cli.checkpoint import Checkpoint, save_checkpoint
from cmr_cli.cli import main
from cmr_cli.data import load_category
from cmr_cli.errors import CmrError
from cmr_cli.export import canonical_to_gltf
from cmr_cli.export.shapes import mode_steps, render_shapes, shape_pca
from cmr_cli.mesh import symmetric_icosphere
from cmr_cli.model import CMRNet, MeshTopology, ModelConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gltf_validate import summary, validate, validator_missing  # noqa: E402
from test_export_gltf import read_glb  # noqa: E402

LEVEL = 2  # 162 vertices, 320 faces


def make_net(seed: int = 0) -> CMRNet:
    torch.manual_seed(seed)
    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(LEVEL), LEVEL)
    cfg = ModelConfig(image_size=48, uv_height=8, uv_width=16, num_keypoints=15, tex_upconv=1, tex_channels=8,
                      tex_fc_layers=1, tex_convs=1)
    net = CMRNet(cfg, topo)
    with torch.no_grad():
        m = net.mean_free
        m[:, 1] *= 1.6  # long along the body axis, flat, with a bent back: not a sphere
        m[:, 2] *= 0.7
        m[:, 1] -= 0.3 * m[:, 2] ** 2
        net.vert2kp_logits.copy_(30 * torch.randn_like(net.vert2kp_logits))  # near one-hot: on the surface
        net.shape_predictor.pred_layer.weight.normal_(0, 0.02)
    return net.eval()


def save_net(net: CMRNet, path: Path, category=None) -> Path:
    spec = load_category("cub") if category is None else category
    save_checkpoint(path, Checkpoint(model_config=net.cfg.to_dict(), mesh=net.mesh.to_dict(), category=spec.to_json(),
                                     options={"texture_loss": "l1-ssim", "train": {"padding": 0.05}},
                                     model=net.state_dict(), optimizer=None, train_state={"epoch": 1, "step": 1}))
    return path


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    net = make_net()
    return net, save_net(net, d / "model.pt")


@pytest.fixture(scope="module")
def birds(tmp_path_factory):
    d = tmp_path_factory.mktemp("coll") / "birds"
    assert main(["synth", str(d), "--n-train", "7", "--n-test", "2", "--image-size", "64", "--seed", "11",
                 "--workers", "1"]) == 0
    return d


def check_valid(*paths):
    """Khronos validator: 0 errors, 0 warnings (skipped without node / the npm package,
    unless CMR_REQUIRE_GLTF_VALIDATOR=1)."""
    if validator_missing() is not None:
        assert os.environ.get("CMR_REQUIRE_GLTF_VALIDATOR") != "1", validator_missing()
        return
    for rep in validate(*paths):
        assert rep["issues"]["numErrors"] == 0 and rep["issues"]["numWarnings"] == 0, summary(rep)


def glb_positions(path) -> tuple[dict, np.ndarray]:
    """The GLB's JSON and the POSITION array ``(V, 3)`` of its first mesh (the shape)."""
    doc, binary = read_glb(path)
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    view = doc["bufferViews"][acc["bufferView"]]
    pos = np.frombuffer(binary, np.float32, acc["count"] * 3, view.get("byteOffset", 0) + acc.get("byteOffset", 0))
    return doc, pos.reshape(-1, 3)


# --------------------------------------------------------------------------- mean shape

def test_mean_shape_glb_reproduces_the_checkpoints_mean_shape(ckpt, tmp_path, capsys):
    net, path = ckpt
    out = tmp_path / "mean.glb"
    assert main(["export", str(path), "--mean-shape", "-o", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    doc, pos = glb_positions(out)
    with torch.no_grad():
        mean = net.mean_shape().double().numpy()
        kp = (net.vert2kp().double() @ net.mean_shape().double()).numpy()
    assert pos.shape == (162, 3) == mean.shape
    assert np.allclose(pos, canonical_to_gltf(mean), atol=1e-6)
    # One triangle per model face: 320 faces, 960 indices.
    prim = doc["meshes"][0]["primitives"][0]
    assert doc["accessors"][prim["indices"]]["count"] == 3 * 320 == 3 * len(net.faces)
    # Keypoints: named nodes under "keypoints", at vert2kp @ mean (glTF frame), with markers.
    parent = next(n for n in doc["nodes"] if n.get("name") == "keypoints")
    kids = [doc["nodes"][i] for i in parent["children"]]
    names = load_category("cub").keypoints
    assert [k["name"] for k in kids] == list(names)
    assert np.allclose([k["translation"] for k in kids], canonical_to_gltf(kp), atol=1e-6)
    assert all("mesh" in k for k in kids)
    check_valid(out)


def test_mean_shape_obj_and_ply_and_canonical_frame(ckpt, tmp_path):
    import trimesh

    net, path = ckpt
    mean = net.mean_shape().detach().double().numpy()
    assert main(["export", str(path), "--mean-shape", "-o", str(tmp_path / "m.obj")]) == 0
    m = trimesh.load(tmp_path / "m.obj", process=False)
    assert m.vertices.shape == (162, 3) and m.faces.shape == (320, 3)
    assert np.allclose(m.vertices, canonical_to_gltf(mean), atol=1e-5)
    assert "# keypoint Beak" in (tmp_path / "m.obj").read_text()
    assert main(["export", str(path), "--mean-shape", "-o", str(tmp_path / "m.ply"), "--frame", "canonical"]) == 0
    p = trimesh.load(tmp_path / "m.ply", process=False)
    assert np.allclose(p.vertices, mean, atol=1e-5) and len(p.faces) == 320
    assert main(["export", str(path), "--mean-shape", "--no-markers", "-o", str(tmp_path / "n.glb")]) == 0
    doc, _ = read_glb(tmp_path / "n.glb")
    assert len(doc["meshes"]) == 1


# --------------------------------------------------------------------------- PCA

def test_shape_pca_recovers_known_modes():
    rng = np.random.default_rng(0)
    V, N = 40, 300
    basis, _ = np.linalg.qr(rng.normal(size=(3 * V, 3)))  # three orthonormal directions
    sd = np.array([3.0, 1.5, 0.5])
    coef = rng.normal(size=(N, 3))
    coef = (coef - coef.mean(0)) @ np.linalg.inv(np.linalg.cholesky(np.cov(coef.T)).T)  # exactly white
    offset = rng.normal(size=3 * V) * 0.1
    D = (coef * sd) @ basis.T + offset
    mean = rng.normal(size=(V, 3))
    s = shape_pca(D.reshape(N, V, 3), mean, 3)
    assert s.num_samples == N and s.modes.shape == (3, V, 3)
    assert np.allclose(s.sigma, sd, rtol=1e-9)
    assert np.allclose(s.explained, sd ** 2 / np.sum(sd ** 2))
    for m in range(3):  # the same directions, up to sign, and the sign rule holds
        assert abs(abs(s.modes[m].ravel() @ basis[:, m]) - 1) < 1e-9
        flat = s.modes[m].ravel()
        assert flat[np.argmax(np.abs(flat))] > 0
    assert np.allclose(s.mean_delta.ravel(), offset, atol=1e-12)
    assert np.allclose(s.center, mean + offset.reshape(V, 3))
    assert np.allclose(s.shape(0, 2.0), s.center + 2 * 3.0 * s.modes[0])
    c = s.coefficients(D.reshape(N, V, 3))
    assert np.allclose(c.std(0, ddof=1), sd) and np.allclose(np.abs(c), np.abs(coef * sd), atol=1e-9)


def test_shape_pca_errors():
    rng = np.random.default_rng(1)
    mean = np.zeros((10, 3))
    one_dir = np.outer(rng.normal(size=6), rng.normal(size=30)).reshape(6, 10, 3)
    with pytest.raises(CmrError, match="vary in only 1 direction"):
        shape_pca(one_dir, mean, 2)
    with pytest.raises(CmrError, match="at least 2 images"):
        shape_pca(one_dir[:1], mean, 1)
    with pytest.raises(CmrError, match="must be"):
        shape_pca(one_dir, np.zeros((9, 3)), 1)
    assert np.allclose(mode_steps(5, 2.0), [-2, -1, 0, 1, 2])
    with pytest.raises(CmrError):
        mode_steps(1)


def test_render_shapes_sizes_compare():
    sm = symmetric_icosphere(2)
    v = np.stack([sm.verts, 0.5 * sm.verts])
    img = render_shapes(v, sm.faces, size=64)
    assert img.shape == (2, 64, 64, 3) and img.dtype == np.uint8
    cover = (img < 250).any(axis=3).sum(axis=(1, 2))
    assert cover[0] > 0.5 * 64 * 64 * 0.6 and 0.18 < cover[1] / cover[0] < 0.32  # half the radius: a quarter the area


# --------------------------------------------------------------------------- shape space CLI

def test_shape_space_cli(ckpt, birds, tmp_path, capsys):
    from PIL import Image

    net, path = ckpt
    out = tmp_path / "space"
    assert main(["export", str(path), "--shape-space", str(birds), "-o", str(out), "--modes", "2", "--steps", "3",
                 "--batch-size", "3", "--device", "cpu", "--grid-size", "96"]) == 0
    text = capsys.readouterr().out
    assert "look at" in text
    js = json.loads((out / "shape_space.json").read_text())
    assert js["num_images"] == 7 and js["steps_sd"] == [-2.0, 0.0, 2.0]
    assert js["files"]["modes"] == [["mode1_-2.0sd.glb", "centre.glb", "mode1_+2.0sd.glb"],
                                    ["mode2_-2.0sd.glb", "centre.glb", "mode2_+2.0sd.glb"]]
    files = sorted(p.name for p in out.iterdir())
    assert files == sorted(["centre.glb", "mode1_-2.0sd.glb", "mode1_+2.0sd.glb", "mode2_-2.0sd.glb",
                            "mode2_+2.0sd.glb", "shape_space.png", "shape_space.json", "shape_space.npz"])
    # Independent check: the model's deformations of the same crops, PCA'd here.
    from cmr_cli.commands.export import _collection_dataset
    from cmr_cli.checkpoint import load_checkpoint

    ds, _ = _collection_dataset(birds, "train", None, load_checkpoint(path), path)
    from cmr_cli.data.dataset import collate_crops

    with torch.no_grad():
        delta = net(collate_crops([ds[i] for i in range(len(ds))]).image, texture=False).delta.double().numpy()
    ref = shape_pca(delta, net.mean_shape().detach().double().numpy(), 2)
    with np.load(out / "shape_space.npz") as z:
        assert np.allclose(z["sigma"], ref.sigma, rtol=1e-4)
        assert np.allclose(z["center"], ref.center, atol=1e-6)
    for name, (m, k) in {"mode1_+2.0sd.glb": (0, 2.0), "mode2_-2.0sd.glb": (1, -2.0), "centre.glb": (0, 0.0)}.items():
        _, pos = glb_positions(out / name)
        assert np.allclose(pos, canonical_to_gltf(ref.shape(m, k)), atol=1e-4), name
    assert ref.sigma[0] > 1e-3  # the meshes really differ
    png = Image.open(out / "shape_space.png")
    assert png.size == (120 + 3 * 96, 28 + 26 + 2 * 96)
    check_valid(*(out / f for f in files if f.endswith(".glb")))
    # obj format, annotation file as the input
    out2 = tmp_path / "space_obj"
    assert main(["export", str(path), "--shape-space", str(birds / "test.mat"), "-o", str(out2), "--modes", "1",
                 "--steps", "2", "--format", "obj", "--device", "cpu", "--grid-size", "48"]) == 0
    assert (out2 / "mode1_-2.0sd.obj").is_file() and (out2 / "mode1_-2.0sd.mtl").is_file()
    assert not (out2 / "centre.png").exists()


# --------------------------------------------------------------------------- errors

def one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and len(err.splitlines()) <= 2, err  # rich may wrap one line
    for n in needles:
        assert n in err.replace("\n", " "), err
    return err


def test_bad_input(ckpt, birds, tmp_path, capsys):
    net, path = ckpt
    assert main(["export", str(path), "--mean-shape", "-o", str(tmp_path / "m.stl")]) == 1
    one_line_error(capsys, "unknown mesh format", "m.stl")
    assert main(["export", str(tmp_path / "nope.pt"), "--mean-shape", "-o", str(tmp_path / "m.glb")]) == 1
    one_line_error(capsys, "no such file")
    assert main(["export", str(path), "-o", str(tmp_path / "m.glb")]) == 1
    one_line_error(capsys, "--mean-shape")
    # Tampered checkpoint: one byte changed.
    bad = tmp_path / "bad.pt"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    assert main(["export", str(bad), "--mean-shape", "-o", str(tmp_path / "m.glb")]) == 1
    one_line_error(capsys, "bad.pt")
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(path.read_bytes()[:1000])
    assert main(["export", str(trunc), "--mean-shape", "-o", str(tmp_path / "m.glb")]) == 1
    one_line_error(capsys, "truncated or corrupt")
    assert not (tmp_path / "m.glb").exists()
    # A collection of another category than the checkpoint's.
    other = json.loads((birds / "category.json").read_text())
    ren = {n: f"Fish{n}" for n in other["keypoints"]}  # same structure, other names
    other = {"name": "fish", "keypoints": [ren[n] for n in other["keypoints"]],
             **{k: [[ren[a], ren[b]] for a, b in other[k]] for k in ("flip_pairs", "x_axis", "y_axis")}}
    odir = tmp_path / "fish"
    odir.mkdir()
    (odir / "category.json").write_text(json.dumps(other))
    (odir / "train.mat").write_bytes((birds / "train.mat").read_bytes())
    (odir / "images").symlink_to(birds / "images")
    assert main(["export", str(path), "--shape-space", str(odir), "-o", str(tmp_path / "s")]) == 1
    one_line_error(capsys, "not the model's", "fish")
    assert not (tmp_path / "s").exists()
    # Too few images for the modes; bad --format; output folder is a file.
    assert main(["export", str(path), "--shape-space", str(birds), "--split", "test", "--modes", "2",
                 "-o", str(tmp_path / "s"), "--device", "cpu"]) == 1
    one_line_error(capsys, "at least 3 images")
    assert main(["export", str(path), "--shape-space", str(birds), "--format", "stl", "-o", str(tmp_path / "s")]) == 1
    one_line_error(capsys, "unknown mesh format")
    (tmp_path / "f").write_text("x")
    assert main(["export", str(path), "--shape-space", str(birds), "-o", str(tmp_path / "f")]) == 1
    one_line_error(capsys, "is a file")
    assert (tmp_path / "f").read_text() == "x"


def test_failed_write_keeps_the_previous_file(ckpt, tmp_path, monkeypatch, capsys):
    net, path = ckpt
    out = tmp_path / "mean.glb"
    out.write_bytes(b"previous")
    import os as _os

    def boom(*a, **k):  # the write fails half-way: after the bytes, before the rename
        raise OSError("disk full")

    monkeypatch.setattr(_os, "fsync", boom)
    assert main(["export", str(path), "--mean-shape", "-o", str(out)]) == 1
    capsys.readouterr()
    assert out.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mean.glb"]


# --------------------------------------------------------------------------- from a saved prediction

def make_prediction():
    from cmr_cli.predict.result import Prediction

    sm = symmetric_icosphere(LEVEL)
    v = sm.verts * np.array([0.8, 1.5, 0.7])
    y, x = np.mgrid[:16, :32] / np.array([16.0, 32.0])[:, None, None]
    uv = np.stack([0.2 + 0.6 * x, 0.3 + 0.4 * np.cos(2 * np.pi * x) ** 2, 0.2 + 0.6 * y]).astype(np.float32)
    names = load_category("cub").keypoints
    kp3 = v[np.linspace(0, len(v) - 1, len(names)).astype(int)]
    return Prediction(source="bird.jpg", verts=v, faces=sm.faces, face_uvs=sm.face_uvs,
                      cam=[0.8, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0], crop=[10.0, 5.0, 100.0], uv_image=uv, kp3d=kp3,
                      kp2d=np.zeros((len(names), 2)), keypoint_names=list(names), category="bird", mean_verts=sm.verts,
                      image_size=[120, 110], crop_size=48, crop_from="bbox", model="model.pt")


def test_prediction_npz_to_glb_obj_ply(tmp_path, capsys):
    import trimesh

    from cmr_cli.predict.result import prediction_mesh, save_prediction

    pred = make_prediction()
    src = save_prediction(pred, tmp_path / "bird.npz")
    glb = tmp_path / "bird.glb"
    assert main(["export", str(src), "-o", str(glb), "--atlas-size", "256"]) == 0
    assert f"wrote {glb}" in capsys.readouterr().out
    doc, pos = glb_positions(glb)
    ref = prediction_mesh(pred, 256)
    assert pos.shape == (ref.num_verts, 3)
    assert np.allclose(pos, canonical_to_gltf(ref.verts), atol=1e-5)
    assert doc["images"][0]["mimeType"] == "image/png" and "baseColorTexture" in \
        doc["materials"][0]["pbrMetallicRoughness"]
    kids = [doc["nodes"][i]["name"] for i in next(n for n in doc["nodes"] if n.get("name") == "keypoints")["children"]]
    assert kids == list(pred.keypoint_names)
    check_valid(glb)
    # OBJ: reloads in trimesh with UVs and the baked texture.
    assert main(["export", str(src), "-o", str(tmp_path / "o" / "bird.obj"), "--atlas-size", "256"]) == 0
    m = trimesh.load(tmp_path / "o" / "bird.obj", process=False)
    assert len(m.faces) == len(pred.faces) and m.visual.uv is not None
    assert np.array_equal(np.asarray(m.visual.material.image.convert("RGB")), ref.texture)
    assert np.allclose(np.unique(np.round(m.vertices, 4), axis=0),
                       np.unique(np.round(canonical_to_gltf(pred.verts), 4), axis=0), atol=2e-4)
    # PLY with colours baked from the texture; untextured GLB.
    assert main(["export", str(src), "-o", str(tmp_path / "bird.ply"), "--atlas-size", "256"]) == 0
    p = trimesh.load(tmp_path / "bird.ply", process=False)
    assert len(p.vertices) == pred.num_verts and p.visual.vertex_colors[:, :3].std() > 5
    assert main(["export", str(src), "-o", str(tmp_path / "plain.glb"), "--no-texture"]) == 0
    doc, pos = glb_positions(tmp_path / "plain.glb")
    assert "images" not in doc and np.allclose(pos, canonical_to_gltf(pred.verts), atol=1e-6)


def test_prediction_bad_input(tmp_path, capsys):
    from cmr_cli.predict.result import save_prediction

    src = save_prediction(make_prediction(), tmp_path / "bird.npz")
    assert main(["export", str(src), "-o", str(tmp_path / "bird.fbx")]) == 1
    one_line_error(capsys, "unknown mesh format")
    assert main(["export", str(src), "--mean-shape", "-o", str(tmp_path / "m.glb")]) == 1
    one_line_error(capsys, "from a checkpoint")
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    assert main(["export", str(other), "-o", str(tmp_path / "o.glb")]) == 1
    one_line_error(capsys, "not a cmr prediction")
    assert not (tmp_path / "o.glb").exists() and not (tmp_path / "bird.fbx").exists()


def test_prediction_json_names_the_npz(tmp_path, capsys):
    from cmr_cli.predict.result import save_prediction, write_prediction_json

    pred = make_prediction()
    npz = save_prediction(pred, tmp_path / "bird.npz")
    js = write_prediction_json(pred, tmp_path / "bird.json", {"mesh": "elsewhere/bird.npz"})  # found beside it
    assert main(["export", str(js), "-o", str(tmp_path / "b.glb"), "--no-texture"]) == 0
    _, pos = glb_positions(tmp_path / "b.glb")
    assert np.allclose(pos, canonical_to_gltf(pred.verts), atol=1e-6)
    js2 = write_prediction_json(pred, tmp_path / "glb.json", {"mesh": str(tmp_path / "bird.glb")})
    assert main(["export", str(js2), "-o", str(tmp_path / "c.glb")]) == 1
    one_line_error(capsys, "not the mesh", "PRED.npz")
    assert npz.is_file() and not (tmp_path / "c.glb").exists()


# --------------------------------------------------------------------------- edge cases

def glb_accessor(doc, binary, name: str) -> np.ndarray:
    """The first primitive's ``name`` attribute (POSITION, TEXCOORD_0, ...) as float32 rows."""
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"][name]]
    view = doc["bufferViews"][acc["bufferView"]]
    width = {"VEC2": 2, "VEC3": 3}[acc["type"]]
    arr = np.frombuffer(binary, np.float32, acc["count"] * width, view.get("byteOffset", 0) + acc.get("byteOffset", 0))
    return arr.reshape(-1, width)


def glb_texture_size(doc, binary) -> tuple[int, int]:
    import io

    from PIL import Image

    view = doc["bufferViews"][doc["images"][0]["bufferView"]]
    start = view.get("byteOffset", 0)
    return Image.open(io.BytesIO(binary[start:start + view["byteLength"]])).size


def test_obj_export_never_replaces_the_photo_or_other_users_files(ckpt, tmp_path, monkeypatch, capsys):
    """`cmr predict bird.png -o bird.npz; cmr export bird.npz -o bird.obj` must not turn the
    photo bird.png into the texture atlas; nor may the implied .mtl / .png replace any
    file an earlier export of that name did not write (unless --force, never the photo)."""
    from PIL import Image

    from cmr_cli.predict.result import save_prediction

    monkeypatch.chdir(tmp_path)
    pred = make_prediction()
    pred.source = "bird.png"  # as cmr predict records `cmr predict bird.png`
    save_prediction(pred, Path("bird.npz"))
    Image.new("RGB", (40, 30), (200, 10, 10)).save("bird.png")
    photo = Path("bird.png").read_bytes()
    for extra in ([], ["--force"]):
        assert main(["export", "bird.npz", "-o", "bird.obj", "--atlas-size", "64", *extra]) == 1
        one_line_error(capsys, "bird.png", "the image the prediction came from")
        assert Path("bird.png").read_bytes() == photo
        assert not Path("bird.obj").exists() and not Path("bird.mtl").exists()
    # The prediction in a sub-folder, the photo in the current folder (where predict ran).
    Path("preds").mkdir()
    save_prediction(pred, Path("preds/bird.npz"))
    assert main(["export", "preds/bird.npz", "-o", "bird.obj", "--atlas-size", "64", "--force"]) == 1
    one_line_error(capsys, "the image the prediction came from")
    assert Path("bird.png").read_bytes() == photo
    # Another user file: a picture pic.png, a material notes.mtl.
    Image.new("RGB", (8, 8), (0, 90, 0)).save("pic.png")
    pic = Path("pic.png").read_bytes()
    assert main(["export", "bird.npz", "-o", "pic.obj", "--atlas-size", "64"]) == 1
    one_line_error(capsys, "pic.png", "no earlier export of pic.obj", "--force")
    assert Path("pic.png").read_bytes() == pic and not Path("pic.obj").exists()
    Path("notes.mtl").write_text("newmtl mine\nKd 1 0 0\n")
    assert main(["export", "bird.npz", "-o", "notes.obj", "--no-texture"]) == 1
    one_line_error(capsys, "notes.mtl")
    assert Path("notes.mtl").read_text() == "newmtl mine\nKd 1 0 0\n"
    assert main(["export", "bird.npz", "-o", "notes.obj", "--no-texture", "--force"]) == 0  # asked for
    assert Path("notes.mtl").read_text().startswith("# cmr")
    capsys.readouterr()
    # Re-exporting over an earlier export of the same name is fine (its .mtl names its .png) ...
    assert main(["export", "bird.npz", "-o", "out/a.obj", "--atlas-size", "64"]) == 0
    assert main(["export", "bird.npz", "-o", "out/a.obj", "--atlas-size", "32"]) == 0
    assert Image.open("out/a.png").size == (32, 32)
    # ... but an untextured one's .mtl names no .png: a picture put there later is the user's.
    assert main(["export", "bird.npz", "-o", "out/c.obj", "--no-texture"]) == 0
    Image.new("RGB", (8, 8)).save("out/c.png")
    c = Path("out/c.png").read_bytes()
    assert main(["export", "bird.npz", "-o", "out/c.obj", "--atlas-size", "64"]) == 1
    one_line_error(capsys, "c.png")
    assert Path("out/c.png").read_bytes() == c
    # The mean shape's OBJ (a .mtl beside it) follows the same rule.
    Path("mean.mtl").write_text("user's\n")
    assert main(["export", str(ckpt[1]), "--mean-shape", "-o", "mean.obj"]) == 1
    one_line_error(capsys, "mean.mtl")
    assert Path("mean.mtl").read_text() == "user's\n" and not Path("mean.obj").exists()


def test_prediction_json_resolves_from_its_own_folder(tmp_path, monkeypatch, capsys):
    """`cmr predict ... -o out/bird.npz --json out/bird.json` records "out/bird.npz" (the
    path as given); exported from another folder holding another out/bird.npz, the JSON's
    own prediction is the one converted, and a prediction that is not the one the JSON
    describes is refused."""
    from cmr_cli.predict.result import save_prediction, write_prediction_json

    a = make_prediction()
    b = make_prediction()
    b.source, b.verts, b.cam = "other.jpg", b.verts * 1.3, b.cam + np.float32(0.01)
    (tmp_path / "out").mkdir()
    save_prediction(a, tmp_path / "out" / "bird.npz")
    js = write_prediction_json(a, tmp_path / "out" / "bird.json", {"mesh": "out/bird.npz"})
    (tmp_path / "other" / "out").mkdir(parents=True)
    save_prediction(b, tmp_path / "other" / "out" / "bird.npz")  # what the current folder would find
    monkeypatch.chdir(tmp_path / "other")
    assert main(["export", str(js), "-o", "a.glb", "--no-texture"]) == 0
    _, pos = glb_positions(tmp_path / "other" / "a.glb")
    assert np.allclose(pos, canonical_to_gltf(a.verts), atol=1e-6)
    # From the folder cmr predict ran in: "out/bird.npz" is not out/out/bird.npz; found beside the JSON.
    monkeypatch.chdir(tmp_path)
    assert main(["export", "out/bird.json", "-o", "b.glb", "--no-texture"]) == 0
    assert np.allclose(glb_positions(tmp_path / "b.glb")[1], canonical_to_gltf(a.verts), atol=1e-6)
    # Only a different prediction where the JSON points: refused, naming the JSON.
    js2 = write_prediction_json(a, tmp_path / "other" / "x.json", {"mesh": "out/bird.npz"})
    monkeypatch.chdir(tmp_path / "other")
    capsys.readouterr()
    assert main(["export", str(js2), "-o", "c.glb", "--no-texture"]) == 1
    one_line_error(capsys, "x.json", "not the prediction this JSON describes", "source")
    # Same source, another camera: refused too.
    c = make_prediction()
    c.cam = c.cam.copy()
    c.cam[0] += 1e-3
    save_prediction(c, tmp_path / "other" / "c.npz")
    js3 = write_prediction_json(a, tmp_path / "other" / "c.json", {"mesh": str(tmp_path / "other" / "c.npz")})
    assert main(["export", str(js3), "-o", "c.glb", "--no-texture"]) == 1
    one_line_error(capsys, "camera")
    assert not (tmp_path / "other" / "c.glb").exists()


def test_shape_view_rotation_looks_from_above():
    """The shape-space figure's view: from the object's right side (canonical -X), head
    (-Y) to the right, back (+Z) up, and from above: the direction to the viewer has
    canonical z = sin(elevation) > 0 (it was -sin: the birds were seen from below)."""
    from cmr_cli.export.shapes import shape_view_rotation

    for a in (-40.0, 0.0, 30.0):
        for e in (10.0, 25.0, 60.0):
            R = shape_view_rotation(a, e)
            assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
            to_viewer, up, right = R.T @ [0, 0, -1], R.T @ [0, -1, 0], R.T @ [1, 0, 0]
            assert np.isclose(to_viewer[2], np.sin(np.deg2rad(e))) and to_viewer[2] > 0
            assert up[2] > 0 and np.isclose(right[2], 0)  # back up; the horizon stays level
            assert np.isclose(right[1], -np.cos(np.deg2rad(a)))  # head (-Y) to the right
            assert (to_viewer[1] < 0) == (a < 0)  # negative azimuth: head towards the viewer
            assert to_viewer[0] < 0  # the object's right side (+X is right -> left)
    assert (shape_view_rotation().T @ [0, 0, -1])[2] > 0  # the default view too
    R0 = shape_view_rotation(0, 0)
    assert np.allclose(R0.T @ [0, 0, -1], [-1, 0, 0]) and np.allclose(R0.T @ [0, -1, 0], [0, 0, 1])


def test_shape_renders_put_the_back_up_and_the_head_right():
    """render_shapes draws the view's y downwards: a dorsal (+Z) bump is at the top of
    the render, a head (-Y) bump on the right."""
    from cmr_cli.export.shapes import shape_view_rotation

    sm = symmetric_icosphere(2)
    v = np.asarray(sm.verts, np.float64)

    def bump(d):
        return v + np.maximum(v @ np.asarray(d, float) - 0.7, 0)[:, None] * 4 * np.asarray(d, float)

    for d, axis, sign in (([0, 0, 1], 0, -1), ([0, -1, 0], 1, +1)):
        img = render_shapes(bump(d)[None], sm.faces, size=64, rotation=shape_view_rotation(0, 0))[0]
        rows, cols = np.nonzero((img < 250).any(axis=2))
        coord = (rows, cols)[axis]
        mid = (coord.min() + coord.max()) / 2  # the bump pulls the extent, the body the mass
        assert sign * (mid - coord.mean()) > 2, (d, mid, coord.mean())


@pytest.mark.parametrize("args, needle", [
    (["--grid-size", "0"], "--grid-size"), (["--grid-size", "-3"], "--grid-size"),
    (["--grid-size", "4096"], "--grid-size"), (["--range", "inf"], "--range"), (["--range", "nan"], "--range"),
    (["--range", "0"], "--range"), (["--range", "-1"], "--range"), (["--range", "1e6"], "--range"),
    (["--steps", "1"], "--steps"), (["--steps", "100000"], "--steps"), (["--modes", "0"], "--modes"),
    (["--modes", "500"], "--modes"), (["--max-images", "0"], "--max-images"), (["--batch-size", "0"], "--batch-size"),
    (["--steps", "50", "--modes", "20", "--grid-size", "2048"], "shape_space.png would be"),
])
def test_shape_space_bad_numbers_fail_before_any_work(ckpt, birds, tmp_path, capsys, monkeypatch, args, needle):
    import cmr_cli.commands.export as ex

    net, path = ckpt

    def no_work(*a, **k):
        raise AssertionError("the model was loaded before the options were checked")

    monkeypatch.setattr(ex, "_load_net", no_work)
    out = tmp_path / "s"
    assert main(["export", str(path), "--shape-space", str(birds), "-o", str(out), "--device", "cpu", *args]) == 1
    one_line_error(capsys, needle)
    assert not out.exists()


def test_shape_space_obj_keeps_a_users_mtl(ckpt, birds, tmp_path, capsys):
    net, path = ckpt
    out = tmp_path / "s"
    out.mkdir()
    (out / "centre.mtl").write_text("mine\n")
    assert main(["export", str(path), "--shape-space", str(birds), "-o", str(out), "--format", "obj"]) == 1
    one_line_error(capsys, "centre.mtl")
    assert sorted(p.name for p in out.iterdir()) == ["centre.mtl"]


def test_mode_steps_refuses_infinite_range():
    for bad in (float("inf"), float("nan"), 0.0, -2.0):
        with pytest.raises(CmrError, match="range"):
            mode_steps(5, bad)


def test_export_of_a_saved_prediction_is_what_predict_writes(ckpt, tmp_path, capsys):
    """`cmr predict IMG -o a.glb` == `cmr predict IMG -o a.npz; cmr export a.npz -o b.glb`:
    no keypoint markers and the atlas side predict picks (this model's UV width 16 -> 256,
    not 1024); --markers / --atlas-size still change them."""
    from PIL import Image

    net, path = ckpt
    rng = np.random.default_rng(3)
    img = tmp_path / "photo.png"
    Image.fromarray(rng.integers(0, 255, (50, 60, 3), dtype=np.uint8)).save(img)
    common = ["--model", str(path), "--device", "cpu"]
    assert main(["predict", str(img), "-o", str(tmp_path / "a.glb"), *common]) == 0
    assert main(["predict", str(img), "-o", str(tmp_path / "a.npz"), *common]) == 0
    assert main(["export", str(tmp_path / "a.npz"), "-o", str(tmp_path / "b.glb")]) == 0
    assert "256 px texture" in capsys.readouterr().out
    (da, ba), (db, bb) = read_glb(tmp_path / "a.glb"), read_glb(tmp_path / "b.glb")
    assert len(da["meshes"]) == len(db["meshes"]) == 1  # no marker meshes
    for attr in ("POSITION", "TEXCOORD_0"):
        assert np.array_equal(glb_accessor(da, ba, attr), glb_accessor(db, bb, attr)), attr
    assert glb_texture_size(da, ba) == glb_texture_size(db, bb) == (256, 256)
    assert [n.get("name") for n in da["nodes"]] == [n.get("name") for n in db["nodes"]]
    assert (tmp_path / "a.glb").read_bytes() == (tmp_path / "b.glb").read_bytes()
    # The flags still change them.
    assert main(["export", str(tmp_path / "a.npz"), "-o", str(tmp_path / "c.glb"), "--markers",
                 "--atlas-size", "128"]) == 0
    dc, bc = read_glb(tmp_path / "c.glb")
    assert len(dc["meshes"]) > 1 and glb_texture_size(dc, bc) == (128, 128)


def test_grid_size_limit_in_the_help_is_the_librarys():
    """``cmr export`` repeats ``MAX_GRID_SIZE`` for its help text (registering it imports
    nothing heavy); it must stay the shape-space library's."""
    from cmr_cli.commands import export as cmd
    from cmr_cli.export import shape_space

    assert cmd.MAX_GRID_SIZE == shape_space.MAX_GRID_SIZE
