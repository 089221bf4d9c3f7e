"""``cmr predict``: the predictor library, the crop, the texture modes, the files it
writes, and its bad-input errors -- on a tiny model built in the test (48 px crops,
icosphere level 2, 16 x 32 UV texture), with images made here."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib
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
from cmr_cli.predict import Prediction, load_prediction, prediction_mesh, save_prediction
from cmr_cli.predict.predictor import Predictor, sampled_uv_image, texel_table
from cmr_cli.predict.preprocess import choose_box, crop_square, prepare_image

sys.path.insert(0, str(Path(__file__).parent))
from gltf_validate import validate, validator_missing  # noqa: E402

S = 48


def _tiny_net(seed: int = 0) -> CMRNet:
    torch.manual_seed(seed)
    cfg = ModelConfig(image_size=S, uv_height=16, uv_width=32, tex_upconv=2, tex_channels=16, tex_fc_layers=1,
                      tex_convs=1)
    net = CMRNet(cfg, MeshTopology.from_symmetric_mesh(symmetric_icosphere(2)))
    with torch.no_grad():  # a non-trivial shape and camera (the heads start near zero)
        net.shape_predictor.pred_layer.weight.normal_(0, 0.02)
        net.cam_predictor.quat.bias.copy_(torch.tensor([1.0, 0.3, 0.2, 0.1]))
        net.cam_predictor.scale.bias.fill_(-0.3)
    return net.eval()


def _save(net: CMRNet, path: Path, half: bool = False) -> Path:
    state = {k: (v.half() if half and v.is_floating_point() else v) for k, v in net.state_dict().items()}
    save_checkpoint(path, Checkpoint(net.cfg.to_dict(), net.mesh.to_dict(), load_category("cub").to_json(),
                                     {"train": {"image_size": S}}, state, optimizer=None))
    return path


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("predict")
    net = _tiny_net()
    ck = _save(net, d / "tiny.pt")
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (50, 70, 3), dtype=np.uint8)
    Image.fromarray(img).save(d / "a.jpg", quality=92)
    Image.fromarray(np.roll(img, 20, axis=1)).save(d / "b.png")
    return {"dir": d, "net": net, "ckpt": ck, "a": d / "a.jpg", "b": d / "b.png"}


@pytest.fixture(scope="module")
def predictor(assets):
    return Predictor.load(assets["ckpt"], "cpu")


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error:"), err
    for n in needles:
        assert n in err, err
    return err


# --------------------------------------------------------------------------- library

def test_prediction_matches_the_network_and_round_trips(tmp_path, assets, predictor):
    crop = prepare_image(assets["a"], S)
    [p] = predictor.predict([crop], ["a.jpg"])
    x = torch.from_numpy(crop.image).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        out = assets["net"](x)
    assert np.allclose(p.verts, out.verts[0].numpy(), atol=1e-5)
    assert np.allclose(p.uv_image, out.uv_image[0].clamp(0, 1).numpy(), atol=1e-5)
    # kp2d: the normalised projection mapped to 0-indexed original pixels, x = x0 + (xn + 1) L / 2.
    from cmr_cli.camera import project

    kn = project(out.kp3d, out.cam)[0].numpy()
    x0, y0, L = crop.box.x0, crop.box.y0, crop.box.size
    assert np.allclose(p.kp2d, np.stack([x0 + (kn[:, 0] + 1) * L / 2, y0 + (kn[:, 1] + 1) * L / 2], 1), atol=1e-3)
    assert p.keypoint_names == list(load_category("cub").keypoints) and p.category == "bird"
    f = save_prediction(p, tmp_path / "p.npz")
    with np.load(f, allow_pickle=False) as z:  # no pickled objects in the file
        assert str(z["format"]) == "cmr-prediction"
    q = load_prediction(f)
    for k in ("verts", "faces", "face_uvs", "cam", "crop", "uv_image", "kp3d", "kp2d", "mean_verts", "image_size"):
        assert np.array_equal(getattr(p, k), getattr(q, k)), k
    assert (q.source, q.category, q.keypoint_names, q.crop_size, q.texture_mode) == \
        (p.source, p.category, p.keypoint_names, S, "predicted")


def test_load_prediction_refuses_foreign_and_broken_files(tmp_path, assets, predictor):
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(CmrError, match="not a cmr prediction"):
        load_prediction(tmp_path / "other.npz")
    np.savez(tmp_path / "obj.npz", format=np.array([{"x": 1}], dtype=object))
    with pytest.raises(CmrError, match="pickled"):
        load_prediction(tmp_path / "obj.npz")
    [p] = predictor.predict([prepare_image(assets["a"], S)], ["a"])
    good = save_prediction(p, tmp_path / "good.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(good[: len(good) // 2])
    with pytest.raises(CmrError, match="truncated or corrupt"):
        load_prediction(tmp_path / "cut.npz")
    with pytest.raises(CmrError, match="no such"):
        load_prediction(tmp_path / "missing.npz")


def test_half_precision_checkpoint_without_optimizer_loads_as_float32(tmp_path, assets, predictor):
    from cmr_cli.compact import compact_state_dict

    half = Predictor.load(_save(assets["net"], tmp_path / "half.pt", half=True), "cpu")
    assert all(p.dtype == torch.float32 for p in half.net.parameters())
    assert all(b.dtype in (torch.float32, torch.int64) for b in half.net.buffers())
    crop = prepare_image(assets["a"], S)
    [a], [b] = predictor.predict([crop], ["a"]), half.predict([crop], ["a"])
    assert np.abs(a.verts - b.verts).max() < 2e-2 and np.abs(a.cam - b.cam).max() < 2e-2
    # The shipped form (float16 + int8 weights, cmr_cli.compact) too.
    net = assets["net"]
    compact = compact_state_dict(net.state_dict(), int8_min_numel=10_000)
    save_checkpoint(tmp_path / "c.pt", Checkpoint(net.cfg.to_dict(), net.mesh.to_dict(),
                                                  load_category("cub").to_json(), {}, compact))
    c = Predictor.load(tmp_path / "c.pt", "cpu")
    [cc] = c.predict([crop], ["a"])
    assert all(p.dtype == torch.float32 for p in c.net.parameters())
    assert np.abs(a.verts - cc.verts).max() < 5e-2 and np.isfinite(cc.uv_image).all()


def test_batched_prediction_equals_one_by_one(assets, predictor):
    crops = [prepare_image(assets["a"], S), prepare_image(assets["b"], S)]
    both = predictor.predict(crops, ["a", "b"])
    single = [predictor.predict([c], [n])[0] for c, n in zip(crops, "ab")]
    for x, y in zip(both, single):
        assert np.allclose(x.verts, y.verts, atol=1e-5) and np.allclose(x.uv_image, y.uv_image, atol=1e-5)


# --------------------------------------------------------------------------- crop

def test_bbox_crop_is_the_release_crop(tmp_path):
    """A black box on white at known pixels: with --bbox it fills the crop less the 5%
    margins (the square side is 1.1 x the box's long side); the same crop as CropDataset's."""
    W, H = 120, 90
    x1, y1, x2, y2 = 30, 20, 79, 59  # 50 x 40 px, inclusive
    img = np.full((H, W, 3), 255, np.uint8)
    img[y1:y2 + 1, x1:x2 + 1] = 0
    Image.fromarray(img).save(tmp_path / "r.png")
    c = prepare_image(tmp_path / "r.png", 110, bbox=np.array([x1, y1, x2, y2], float))
    # Side 1.1 * 50 = 55 px -> 110 crop px, 2 crop px per image pixel; centre (54.5, 39.5).
    assert c.box.size == pytest.approx(55.0) and c.box.x0 == pytest.approx(54.5 - 27.0)
    assert c.box.y0 == pytest.approx(39.5 - 27.0)
    dark = c.image[..., 0] < 128
    cols, rows = np.flatnonzero(dark.any(0)), np.flatnonzero(dark.any(1))
    # Box x in [30, 79] -> crop (x - 27.5) * 2 = [5, 103]; y in [20, 59] -> (y - 12.5) * 2 = [15, 93].
    assert abs(cols[0] - 5) <= 1 and abs(cols[-1] - 103) <= 1
    assert abs(rows[0] - 15) <= 1 and abs(rows[-1] - 93) <= 1
    # The mask of the same box gives the same crop.
    m = np.zeros((H, W), np.uint8)
    m[y1:y2 + 1, x1:x2 + 1] = 255
    Image.fromarray(m).save(tmp_path / "m.png")
    cm = prepare_image(tmp_path / "r.png", 110, mask=tmp_path / "m.png")
    assert cm.box[:3] == pytest.approx(c.box[:3]) and np.array_equal(cm.image, c.image) and cm.box.source == "mask"

    # An independent implementation: the training dataset's crop of the same annotation.
    from cmr_cli.data.annotations import ImageAnnotation
    from cmr_cli.data.dataset import CropDataset, CropSettings

    rng = np.random.default_rng(1)
    photo = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    (tmp_path / "im").mkdir()
    Image.fromarray(photo).save(tmp_path / "im" / "p.png")
    parts = np.zeros((3, 15))
    parts[:, 0] = [41.0, 31.0, 1]  # 1-indexed -> pixel (40, 30)
    rec = ImageAnnotation("p.png", np.array([x1, y1, x2, y2], float) + 1, parts, mask=None, width=W, height=H)
    ds = CropDataset([rec], tmp_path / "im", "cub", crop=CropSettings(64), cache=False, require_masks=False)
    s = ds.sample(0)
    mine = prepare_image(tmp_path / "im" / "p.png", 64, bbox=np.array([x1, y1, x2, y2], float))
    assert np.allclose(s.box.numpy(), mine.box.as_array(), atol=1e-4)
    theirs = (s.image.numpy().transpose(1, 2, 0) * 255).round()
    assert np.abs(theirs - mine.image.astype(float)).max() <= 1.0
    from cmr_cli.predict import crop_to_image

    assert np.allclose(crop_to_image(s.keypoints[0, :2].numpy(), mine.box.as_array()), [40.0, 30.0], atol=1e-3)


def test_whole_image_is_padded_white_to_a_square(tmp_path):
    img = np.zeros((30, 60, 3), np.uint8)
    img[..., 1] = 200
    Image.fromarray(img).save(tmp_path / "w.png")
    c = prepare_image(tmp_path / "w.png", 60)
    assert (c.box.x0, c.box.y0, c.box.size, c.box.source) == (0.0, -15.0, 60.0, "image")
    assert np.all(c.image[:14] == 255) and np.all(c.image[46:] == 255)  # white bands
    assert np.all(c.image[16:44, :, 1] == 200) and np.all(c.image[16:44, :, 0] == 0)


def test_any_image_mode_and_exif_orientation(tmp_path):
    """Grayscale, RGBA (composited on white), 16-bit, WebP and an EXIF-rotated JPEG give
    the crop of the image as a viewer shows it."""
    rng = np.random.default_rng(2)
    base = np.kron(rng.integers(0, 256, (6, 8, 3), dtype=np.uint8), np.ones((8, 8, 1), np.uint8))  # 48 x 64
    g = base[..., 0]
    Image.fromarray(g).save(tmp_path / "g.png")
    assert np.array_equal(prepare_image(tmp_path / "g.png", 32).image,
                          crop_square(np.repeat(g[..., None], 3, 2), choose_box(64, 48), 32))
    rgba = np.dstack([base, np.full(g.shape, 255, np.uint8)])
    rgba[:, :32, 3] = 0  # left half transparent -> white
    Image.fromarray(rgba).save(tmp_path / "a.png")
    c = prepare_image(tmp_path / "a.png", 64, use_alpha=False)
    assert np.all(c.image[:, :31] == 255) and np.array_equal(c.image[8:56, 33:], base[:, 33:])
    # By default the alpha is the object's mask: the crop is cut around its box (x 32..63).
    ca = prepare_image(tmp_path / "a.png", 64)
    assert ca.box == choose_box(64, 48, mask=(rgba[..., 3] > 127).astype(np.uint8)) and ca.box.source == "mask"
    assert len(ca.notes) == 1 and "alpha" in ca.notes[0]
    Image.fromarray(g.astype(np.uint16) * 257).save(tmp_path / "g16.png")
    assert np.array_equal(prepare_image(tmp_path / "g16.png", 32).image, prepare_image(tmp_path / "g.png", 32).image)
    Image.fromarray(base).save(tmp_path / "w.webp", lossless=True)
    assert np.array_equal(prepare_image(tmp_path / "w.webp", 64).image[8:56], base)
    # EXIF orientation 6 (rotate 90 clockwise to display): stored 64 x 48, displayed 48 x 64.
    stored = np.ascontiguousarray(np.rot90(base, 1))
    im = Image.fromarray(stored)
    ex = im.getexif()
    ex[0x0112] = 6
    im.save(tmp_path / "r.jpg", exif=ex, quality=100, subsampling=0)
    c = prepare_image(tmp_path / "r.jpg", 64)
    assert c.image_size == (64, 48)
    assert np.abs(c.image[8:56].astype(int) - base.astype(int)).mean() < 6


def test_large_jpeg_is_decoded_reduced_with_the_same_crop(tmp_path):
    from cmr_cli.data.images import load_image

    yy, xx = np.mgrid[:1200, :1600]
    img = np.stack([128 + 100 * np.sin(xx / 53.0), 128 + 100 * np.cos(yy / 41.0), (xx + yy) / 2800 * 255],
                   -1).astype(np.uint8)
    Image.fromarray(img).save(tmp_path / "big.jpg", quality=92)
    for box in (None, np.array([400.0, 200.0, 1199.0, 999.0])):
        c = prepare_image(tmp_path / "big.jpg", S, bbox=box, view_size=64)
        ref = crop_square(load_image(tmp_path / "big.jpg"), choose_box(1600, 1200, box), S)
        assert c.image_size == (1600, 1200) and c.box == choose_box(1600, 1200, box)
        d = np.abs(c.image.astype(int) - ref.astype(int))
        assert d.mean() < 1.0 and d.max() <= 4


def test_large_image_is_area_averaged(tmp_path):
    """A fine checkerboard much larger than the crop averages to grey (no aliasing)."""
    yy, xx = np.mgrid[:800, :800]
    board = (((xx + yy) % 2) * 255).astype(np.uint8)
    c = crop_square(np.repeat(board[..., None], 3, 2), choose_box(800, 800), 32)
    assert np.abs(c.astype(float) - 127.5).max() < 4


# --------------------------------------------------------------------------- texture modes

def test_sampled_texture_paints_visible_texels_and_leaves_holes_magenta():
    """A unit sphere seen straight on (identity rotation) in an image red on the left,
    blue on the right: texels on the near half (z < 0) take the colour of where they
    project; the far half is hidden and so is its mirror, so it stays magenta."""
    sm = symmetric_icosphere(3)
    H, W, Sx = 32, 64, 64
    faces = torch.from_numpy(sm.faces)
    table = texel_table(sm.faces, sm.face_uvs, H, W)
    image = torch.zeros(1, 3, Sx, Sx)
    image[0, 0, :, : Sx // 2] = 1.0  # red left
    image[0, 2, :, Sx // 2:] = 1.0  # blue right
    cam = torch.tensor([[0.8, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    uv, painted = sampled_uv_image(image, torch.from_numpy(sm.verts)[None].float(), cam, faces, table)
    # Texel directions of the spherical map: phi = pi u, theta = (v + 1) pi / 2.
    u = (2 * np.arange(W) + 1) / W - 1
    v = (2 * np.arange(H) + 1) / H - 1
    phi, theta = np.meshgrid(np.pi * u, (v + 1) * np.pi / 2)
    d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    img = uv[0].permute(1, 2, 0).numpy()
    near_left = (d[..., 2] < -0.3) & (d[..., 0] < -0.2)
    near_right = (d[..., 2] < -0.3) & (d[..., 0] > 0.2)
    far = d[..., 2] > 0.3
    assert near_left.sum() > 50 and near_right.sum() > 50 and far.sum() > 200
    assert np.allclose(img[near_left], [1, 0, 0], atol=1e-4)
    assert np.allclose(img[near_right], [0, 0, 1], atol=1e-4)
    assert np.allclose(img[far], [1, 0, 1]) and not painted[0].numpy()[far].any()
    # Turned 90 degrees about y, the camera sees the x > 0 side; the mirror paints x < 0.
    q = np.array([np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0])
    cam2 = torch.tensor([[0.8, 0.0, 0.0, *q]], dtype=torch.float32)
    uv2, painted2 = sampled_uv_image(image, torch.from_numpy(sm.verts)[None].float(), cam2, faces, table)
    # R maps (x, y, z) -> (z, y, -x): the x > 0 half faces the camera and z < 0 lands on
    # the red left. The x < 0 half is hidden and takes its mirror's colours.
    side = np.abs(d[..., 0]) > 0.3
    assert painted2[0].numpy()[side].all() and not painted2[0].numpy()[(d[..., 1] > 0.99)].all()
    col = uv2[0].permute(1, 2, 0).numpy()
    for sx in (side & (d[..., 0] > 0), side & (d[..., 0] < 0)):
        assert np.allclose(col[sx & (d[..., 2] < -0.2)], [1, 0, 0], atol=1e-4)
        assert np.allclose(col[sx & (d[..., 2] > 0.2)], [0, 0, 1], atol=1e-4)


def test_sampled_mode_through_the_predictor(assets, predictor):
    [p] = predictor.predict([prepare_image(assets["a"], S)], ["a"], texture_mode="sampled")
    assert p.texture_mode == "sampled" and p.uv_image.shape == (3, 16, 32)
    magenta = np.all(np.isclose(p.uv_image.transpose(1, 2, 0), [1, 0, 1]), -1)
    assert 0 < magenta.mean() < 0.9  # some texels painted, the back holes left
    # Painted from a larger crop of the same box: the same texels, the same colours up to resampling.
    [q] = predictor.predict([prepare_image(assets["a"], S, detail_size=96)], ["a"], texture_mode="sampled")
    magenta_q = np.all(np.isclose(q.uv_image.transpose(1, 2, 0), [1, 0, 1]), -1)
    assert (magenta == magenta_q).mean() > 0.9 and not np.array_equal(q.uv_image, p.uv_image)


# --------------------------------------------------------------------------- the command

def test_predict_glb_obj_ply_preview_json_turntable(tmp_path, assets, capsys):
    import trimesh

    d = tmp_path / "new" / "folder"  # created
    rc = main(["predict", str(assets["a"]), "-o", str(d / "a.glb"), "--model", str(assets["ckpt"]),
               "--preview", str(d / "a.png"), "--json", str(d / "a.json"), "--turntable", str(d / "a.gif"),
               "--atlas-size", "256", "--preview-size", "64", "--device", "cpu"])
    assert rc == 0, capsys.readouterr().err
    if validator_missing() is None:
        rep = validate(d / "a.glb")[0]
        assert rep["issues"]["numErrors"] == 0, rep["issues"]["messages"][:3]
    glb = trimesh.load(d / "a.glb", force="scene")
    geoms = list(glb.geometry.values())
    assert any(getattr(g.visual, "material", None) is not None and g.visual.uv is not None for g in geoms)
    js = json.loads((d / "a.json").read_text())
    pred_npz = tmp_path / "a.npz"
    assert main(["predict", str(assets["a"]), "-o", str(pred_npz), "--model", str(assets["ckpt"])]) == 0
    p = load_prediction(pred_npz)
    assert js["camera"]["quaternion_wxyz"] == pytest.approx(p.cam[3:].tolist(), abs=1e-6)
    assert js["keypoints_2d"]["Beak"] == pytest.approx(p.kp2d[1].tolist(), abs=1e-3)
    assert js["files"]["mesh"] == str(d / "a.glb") and js["files"]["preview"] == str(d / "a.png")
    pv = Image.open(d / "a.png")
    assert pv.width == 6 * 64 + 5 * 4
    gif = Image.open(d / "a.gif")
    assert gif.n_frames == 36
    # OBJ: .mtl and texture named after it; reloads in trimesh with UVs and the texture.
    assert main(["predict", str(assets["a"]), "-o", str(tmp_path / "m.obj"), "--model", str(assets["ckpt"]),
                 "--atlas-size", "128"]) == 0
    assert (tmp_path / "m.mtl").is_file() and (tmp_path / "m.png").is_file()
    m = trimesh.load(tmp_path / "m.obj", process=False)
    assert len(m.faces) == len(p.faces) and m.visual.uv.shape == (len(m.vertices), 2)
    assert m.visual.material.image.size == (128, 128)
    # Default atlas: 4 x the UV width (32), at least 256.
    assert main(["predict", str(assets["a"]), "-o", str(tmp_path / "d.obj"), "--model", str(assets["ckpt"])]) == 0
    assert Image.open(tmp_path / "d.png").size == (256, 256)
    assert main(["predict", str(assets["a"]), "-o", str(tmp_path / "m.ply"), "--model", str(assets["ckpt"])]) == 0
    assert len(trimesh.load(tmp_path / "m.ply").faces) == len(p.faces)


def test_prediction_mesh_carries_texture_and_keypoints(assets, predictor):
    [p] = predictor.predict([prepare_image(assets["a"], S)], ["a"])
    m = prediction_mesh(p, atlas_size=64)
    assert m.texture.shape == (64, 64, 3) and m.keypoint_names[1] == "Beak"
    assert np.allclose(m.welded()[0][m.welded()[2]], m.verts)
    vw = m.welded()[0]
    assert len(vw) == p.num_verts and np.allclose(np.sort(vw, 0), np.sort(p.verts.astype(float), 0), atol=1e-6)
    # The baked colours are the UV image's colours (a constant texture bakes to itself).
    flat = Prediction(**{**p.__dict__, "uv_image": np.full_like(p.uv_image, 0.25)})
    assert np.all(np.abs(prediction_mesh(flat, atlas_size=32).texture.astype(int) - 64) <= 1)


def test_several_images_skip_the_bad_ones(tmp_path, assets, capsys):
    src = tmp_path / "in"
    src.mkdir()
    for n in ("x.jpg", "y.png"):
        (src / n).write_bytes(assets["a"].read_bytes() if n.endswith("jpg") else assets["b"].read_bytes())
    (src / "z.jpg").write_bytes(assets["a"].read_bytes()[:300])  # truncated
    out = tmp_path / "out"
    rc = main(["predict", str(src), "-o", str(out), "--model", str(assets["ckpt"]), "--format", "npz",
               "--json", str(tmp_path / "js"), "--batch-size", "2"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "1 image(s) failed" in err and "z.jpg" in err
    assert sorted(p.name for p in out.iterdir()) == ["x.npz", "y.npz"]
    assert sorted(p.name for p in (tmp_path / "js").iterdir()) == ["x.json", "y.json"]
    assert load_prediction(out / "y.npz").source.endswith("y.png")


def _huge_png(path: Path, w: int, h: int) -> None:
    """A PNG whose header claims ``w x h`` pixels (a decompression bomb), tiny on disk."""
    def chunk(t, data):
        return struct.pack(">I", len(data)) + t + data + struct.pack(">I", zlib.crc32(t + data) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 10))
                     + chunk(b"IEND", b""))


def test_bad_input_is_one_line_and_exit_1(tmp_path, assets, capsys, monkeypatch):
    ck = ["--model", str(assets["ckpt"])]
    a = str(assets["a"])
    assert main(["predict", str(tmp_path / "nope.jpg"), "-o", str(tmp_path / "x.glb")] + ck) == 1
    _one_line_error(capsys, "nope.jpg", "no such image")
    (tmp_path / "cut.jpg").write_bytes(assets["a"].read_bytes()[:400])
    assert main(["predict", str(tmp_path / "cut.jpg"), "-o", str(tmp_path / "x.glb")] + ck) == 1
    _one_line_error(capsys, "cut.jpg", "cannot decode")
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    assert main(["predict", str(tmp_path / "junk.png"), "-o", str(tmp_path / "x.glb")] + ck) == 1
    _one_line_error(capsys, "junk.png", "cannot decode")
    _huge_png(tmp_path / "bomb.png", 20000, 20000)
    assert main(["predict", str(tmp_path / "bomb.png"), "-o", str(tmp_path / "x.glb")] + ck) == 1
    _one_line_error(capsys, "bomb.png", "too large")
    assert main(["predict", a, "-o", str(tmp_path / "x.glb"), "--bbox", "100,10,200,40"] + ck) == 1  # wholly outside
    _one_line_error(capsys, "outside the image", "70 x 50")
    assert main(["predict", a, "-o", str(tmp_path / "x.glb"), "--bbox", "10,10,5"] + ck) == 1
    _one_line_error(capsys, "--bbox")
    Image.fromarray(np.ones((10, 10), np.uint8) * 255).save(tmp_path / "small_mask.png")
    assert main(["predict", a, "-o", str(tmp_path / "x.glb"), "--mask", str(tmp_path / "small_mask.png")] + ck) == 1
    _one_line_error(capsys, "small_mask.png", "10 x 10", "70 x 50")
    Image.fromarray(np.zeros((50, 70), np.uint8)).save(tmp_path / "empty_mask.png")
    assert main(["predict", a, "-o", str(tmp_path / "x.glb"), "--mask", str(tmp_path / "empty_mask.png")] + ck) == 1
    _one_line_error(capsys, "mask is empty")
    # The output is the input itself (or the OBJ's texture would be): refused, input intact.
    before = assets["b"].read_bytes()
    assert main(["predict", str(assets["b"]), "-o", str(assets["b"].with_suffix(".obj"))] + ck) == 1
    _one_line_error(capsys, "overwrite an input")
    assert main(["predict", a, "-o", str(tmp_path / "x.glb"), "--preview", a] + ck) == 1
    _one_line_error(capsys, "overwrite an input")
    assert assets["b"].read_bytes() == before
    assert main(["predict", a, a, "-o", str(tmp_path / "two.glb")] + ck) == 1
    _one_line_error(capsys, "must be a folder")
    assert main(["predict", a, "-o", str(tmp_path / "same.obj"), "--preview", str(tmp_path / "same.png")] + ck) == 1
    _one_line_error(capsys, "same file")  # the OBJ's texture is same.png
    assert main(["predict", a, "-o", str(tmp_path / "x.stl")] + ck) == 1
    _one_line_error(capsys, ".stl")
    assert main(["predict", a, "-o", str(tmp_path / "x.glb"), "--texture-mode", "magic"] + ck) == 1
    _one_line_error(capsys, "--texture-mode")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"PK\x03\x04 nonsense")
    assert main(["predict", a, "-o", str(tmp_path / "x.glb"), "--model", str(bad)]) == 1
    _one_line_error(capsys, "bad.pt")
    # No --model, no $CMR_MODEL and no shipped model: say to pass --model.
    import cmr_cli.predict.predictor as prm

    monkeypatch.delenv("CMR_MODEL", raising=False)
    monkeypatch.setattr(prm, "default_model_path", lambda: tmp_path / "models" / "none.pt")
    assert main(["predict", a, "-o", str(tmp_path / "x.glb")]) == 1
    _one_line_error(capsys, "--model")
    monkeypatch.setenv("CMR_MODEL", str(assets["ckpt"]))
    assert main(["predict", a, "-o", str(tmp_path / "env.npz")]) == 0
    assert not (tmp_path / "x.glb").exists() and not list(tmp_path.glob(".x.glb*"))  # nothing half-written


def test_cli_help_does_not_import_torch():
    code = ("import sys\nfrom cmr_cli.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "predict" in r.stdout and "texture-transfer" in r.stdout
    assert r.stdout.strip().endswith("NO-TORCH"), r.stdout[-300:]


def test_views_line_up_with_the_crop_and_novel_views_fit_the_frame(assets, predictor):
    from cmr_cli.camera import project
    from cmr_cli.predict.views import render_views, turntable_frames

    [p] = predictor.predict([prepare_image(assets["a"], S)], ["a"])
    P = 96
    [img] = render_views(p, [(None, "lambert", False)], P)
    kn = project(torch.from_numpy(p.verts)[None], torch.from_numpy(p.cam)[None])[0].numpy()
    px = (kn + 1) * P / 2  # crop coordinate x_n sits at view pixel (x_n + 1) P / 2 (index), x_n = 2 x' / S - 1
    obj = np.any(img < 250, axis=2)
    cols, rows = np.flatnonzero(obj.any(0)), np.flatnonzero(obj.any(1))
    lo, hi = np.floor(px.min(0)), np.ceil(px.max(0))
    assert abs(cols[0] - max(lo[0], 0)) <= 1.5 and abs(cols[-1] - min(hi[0], P - 1)) <= 1.5
    assert abs(rows[0] - max(lo[1], 0)) <= 1.5 and abs(rows[-1] - min(hi[1], P - 1)) <= 1.5
    frames = turntable_frames(p, frames=6, size=40)
    assert len(frames) == 6
    for f in frames:
        edge = np.concatenate([f[0], f[-1], f[:, 0], f[:, -1]])
        assert np.all(edge >= 250) and np.any(f < 200)  # the whole mesh in the frame, not cut


def test_loading_a_model_stays_off_the_slow_import_paths(assets):
    """The start-up budget of ``cmr predict``: building the network for a checkpoint (the
    tiny quat-head one and the shipped anchors-head one) must not pull in sympy, which a
    build on the ``meta`` device does through PyTorch's meta kernels (1-2.8 s)."""
    shipped = Path(__file__).resolve().parents[1] / "models" / "synth-birds-cpu.pt"
    code = ("import sys\nfrom cmr_cli.model.load import load_model\n"
            f"for p in {[str(assets['ckpt']), str(shipped)]!r}:\n    load_model(p, 'cpu')\n"
            "print('SYMPY' if 'sympy' in sys.modules else 'NO-SYMPY')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-500:]
    assert r.stdout.strip().endswith("NO-SYMPY"), r.stdout[-300:]
