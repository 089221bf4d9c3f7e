"""``cmr predict --refine``: the fit of a prediction to the photo's outline (and keypoints),
the mirrored anchor scores, and what bad input gets.

The fit's known answers come from a synthetic image: the shipped synthetic-bird model's
mean shape drawn by a known camera gives the target mask (and the true keypoints), and the
fit starts from a camera turned away from the truth.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from cmr_cli.camera import quat_mul, quat_to_rotmat, rotation_angle_deg
from cmr_cli.cli import main
from cmr_cli.model import ModelOutput
from cmr_cli.model.camera_head import AnchorSet, CameraHeadOutput, fit_anchors, mirror_averaged
from cmr_cli.predict import load_prediction
from cmr_cli.predict.predictor import Predictor
from cmr_cli.predict.preprocess import CropBox, crop_square, prepare_image
from cmr_cli.predict.refine import (RefineSettings, crop_mask, fit_scale_translation, fit_target,
                                    keypoint_hypothesis, read_keypoints_json, refine)
from cmr_cli.render.renderer import RasterRenderer, to_render_ndc

ROOT = Path(__file__).resolve().parents[1]
SYNTH_MODEL = ROOT / "models" / "synth-birds-cpu.pt"


def _turn(q: torch.Tensor, deg: float, axis=(0.3, 0.8, 0.5)) -> torch.Tensor:
    a = math.radians(deg) / 2
    ax = torch.tensor(axis, dtype=q.dtype)
    ax = ax / ax.norm()
    dq = torch.cat([torch.tensor([math.cos(a)], dtype=q.dtype), math.sin(a) * ax])[None]
    return quat_mul(dq, q)


def _angle(qa: torch.Tensor, qb: torch.Tensor) -> float:
    return float(rotation_angle_deg(quat_to_rotmat(qa).numpy(), quat_to_rotmat(qb).numpy())[0])


@pytest.fixture(scope="module")
def scene():
    """The synthetic-bird model's mean shape seen by a known camera: its hard silhouette at
    128 px and its projected 3D keypoints."""
    pr = Predictor.load(SYNTH_MODEL, "cpu")
    net = pr.net
    V = net.mean_shape()[None].detach()
    q_true = torch.nn.functional.normalize(torch.tensor([[0.9, 0.2, 0.35, 0.1]]), dim=-1)
    cam_true = torch.cat([torch.tensor([[1.6, 0.05, -0.03]]), q_true], -1)
    mask = RasterRenderer().coverage(to_render_ndc(V, cam_true, 128), net.faces, 128)
    A = net.vert2kp().detach()
    kp3d = torch.einsum("kv,bvc->bkc", A, V)
    from cmr_cli.camera import project

    kp2d = torch.cat([project(kp3d, cam_true), torch.ones(1, kp3d.shape[1], 1)], -1)
    return {"pr": pr, "net": net, "V": V, "q": q_true, "cam": cam_true, "mask": mask, "kp3d": kp3d, "kp2d": kp2d}


def _output(scene, cam: torch.Tensor, head: CameraHeadOutput | None = None) -> ModelOutput:
    V = scene["V"]
    net = scene["net"]
    return ModelOutput(None, torch.zeros_like(V), V, V[0], cam, net.vert2kp().detach(), scene["kp3d"], None, None,
                       head)


# --------------------------------------------------------------------------- the fit

def test_a_camera_20_degrees_off_is_corrected_by_the_outline(scene):
    cam0 = torch.cat([scene["cam"][:, :3], _turn(scene["q"], 20.0)], -1)
    # the camera alone, free to turn (the photo defaults keep the rotation near the network's)
    st = RefineSettings(steps=150, lr_rotation=0.02, lr_shape=0.0, hold_kp=0.0)
    r = refine(scene["net"], _output(scene, cam0), scene["mask"], None, st)
    assert _angle(cam0[:, 3:7], scene["q"]) == pytest.approx(20.0, abs=0.01)
    assert _angle(r.cam[:, 3:7], scene["q"]) < 5.0
    assert float(r.iou_after) > 0.9 > float(r.iou_before)


def test_a_camera_180_degrees_off_is_corrected_by_keypoints(scene):
    """The network's anchor is the back view; the user's keypoints pick the true one."""
    q_wrong = _turn(scene["q"], 180.0, axis=(0.0, 1.0, 0.0))
    hyp = torch.cat([q_wrong, _turn(scene["q"], 8.0), _turn(scene["q"], 90.0)])[None]  # (1, 3, 4)
    logits = torch.tensor([[3.0, 1.0, 0.0]])
    head = CameraHeadOutput("anchors", torch.cat([scene["cam"][:, :3] * 1.2, q_wrong], -1), None, logits, hyp,
                            hyp[0], torch.tensor(0.3))
    out = _output(scene, head.cam, head)
    assert _angle(out.cam[:, 3:7], scene["q"]) == pytest.approx(180.0, abs=0.01)
    r = refine(scene["net"], out, scene["mask"], scene["kp2d"], RefineSettings(steps=150, lr_rotation=0.02))
    assert int(r.network_hypothesis) == 0 and int(r.hypothesis) == 1
    assert _angle(r.cam[:, 3:7], scene["q"]) < 5.0
    assert float(r.iou_after) > 0.85


def test_refinement_is_deterministic_and_keeps_the_mesh_symmetric(scene):
    cam0 = torch.cat([scene["cam"][:, :1] * 0.9, scene["cam"][:, 1:3] + 0.05, _turn(scene["q"], 10.0)], -1)
    st = RefineSettings(steps=12)
    a = refine(scene["net"], _output(scene, cam0), scene["mask"], None, st)
    b = refine(scene["net"], _output(scene, cam0), scene["mask"], None, st)
    assert torch.equal(a.verts, b.verts) and torch.equal(a.cam, b.cam)
    mesh = scene["net"].mesh
    v = a.verts[0].numpy()
    mirrored = v[mesh.mirror] * np.array([-1.0, 1.0, 1.0])
    assert np.abs(mirrored - v).max() < 1e-5
    assert not torch.equal(a.verts, scene["V"])  # the shape did move
    assert float(a.iou_after) > float(a.iou_before)


def test_zero_steps_change_nothing(scene):
    cam0 = torch.cat([scene["cam"][:, :3], _turn(scene["q"], 15.0)], -1)
    r = refine(scene["net"], _output(scene, cam0), scene["mask"], None, RefineSettings(steps=0))
    assert torch.equal(r.verts, scene["V"]) and torch.allclose(r.cam, cam0)
    assert float(r.iou_before) == float(r.iou_after)


def test_fit_scale_translation_recovers_a_known_similarity():
    g = torch.Generator().manual_seed(0)
    p = torch.randn(4, 15, 2, generator=g)
    s = torch.tensor([0.5, 1.0, 2.0, 3.0])
    t = torch.randn(4, 2, generator=g)
    x = s[:, None, None] * p + t[:, None]
    vis = torch.ones(4, 15, dtype=torch.bool)
    vis[1, 5:] = False
    x[1, 5:] += 10.0  # invisible points do not count
    s_, t_, rms = fit_scale_translation(p, x, vis)
    assert torch.allclose(s_, s, atol=1e-5) and torch.allclose(t_, t, atol=1e-5)
    assert float(rms.max()) < 1e-5
    one = torch.zeros(4, 15, dtype=torch.bool)
    one[:, 0] = True
    assert torch.isinf(fit_scale_translation(p, x, one)[2]).all()  # one point: no fit


def test_keypoint_hypothesis_picks_the_rotation_that_reprojects(scene):
    qs = torch.cat([_turn(scene["q"], 120.0), scene["q"], _turn(scene["q"], 40.0)])[None]
    idx, cam = keypoint_hypothesis(qs, scene["kp3d"], scene["kp2d"])
    assert int(idx) == 1
    assert torch.allclose(cam, scene["cam"], atol=1e-4)
    # restricted to the two best-scored hypotheses, the true one (scored last) is out
    idx2, _ = keypoint_hypothesis(qs, scene["kp3d"], scene["kp2d"], torch.tensor([[2.0, -1.0, 1.0]]), top=2)
    assert int(idx2) in (0, 2)


# --------------------------------------------------------------------------- mirrored scores

def test_mirror_averaged_scores_pick_the_mirror_pair():
    g = torch.Generator().manual_seed(1)
    q = torch.nn.functional.normalize(torch.randn(200, 4, generator=g), dim=-1)
    anchors: AnchorSet = fit_anchors(q, 8, seed=0)
    K = 8
    flip = anchors.flip_index
    hyp = anchors.quats[None].expand(2, K, 4)
    logits = torch.randn(2, K, generator=g)

    def head(lg):
        best = lg.argmax(1)
        cam = torch.cat([torch.ones(2, 3), hyp[torch.arange(2), best]], -1)
        return CameraHeadOutput("anchors", cam, None, lg, hyp, anchors.quats, torch.tensor(anchors.sigma))

    # a mirror image that agrees exactly: the average is the image's own scores
    same = mirror_averaged(head(logits), head(logits[:, flip]))
    assert torch.equal(same.logits.argmax(1), logits.argmax(1))
    assert torch.allclose(same.cam, head(logits).cam)
    # a mirror image sure of anchor 3 votes for anchor flip[3] of the image
    sure = torch.full((2, K), -20.0)
    sure[:, 3] = 20.0
    m = mirror_averaged(head(torch.zeros(2, K)), head(sure))
    assert (m.logits.argmax(1) == flip[3]).all()
    assert torch.allclose(m.cam[:, 3:7], anchors.quats[flip[3]].expand(2, 4))


def test_mirror_scores_change_only_the_camera_and_are_off_by_default(scene, tmp_path):
    pr = scene["pr"]
    assert pr.mirror_scores is False
    img = (np.random.default_rng(0).integers(0, 256, (70, 90, 3))).astype(np.uint8)
    Image.fromarray(img).save(tmp_path / "x.png")
    crop = prepare_image(tmp_path / "x.png", pr.crop_size)
    x = pr.batch_tensor([crop])
    with torch.no_grad():
        ref = pr.net(x)
    [one] = pr.predict([crop], ["x"])
    assert np.allclose(one.cam, ref.cam[0].numpy()) and np.allclose(one.verts, ref.verts[0].numpy())
    out, _ = pr.run(x, mirror=True)
    assert torch.equal(out.verts, ref.verts)
    hyps = ref.cam_head.hyp_quats[0]
    assert float((hyps * out.cam[0, 3:7]).sum(-1).abs().max()) == pytest.approx(1.0, abs=1e-3)


# --------------------------------------------------------------------------- targets and files

def test_crop_mask_follows_the_image_crop(tmp_path):
    H, W = 90, 120
    m = np.zeros((H, W), np.uint8)
    m[20:60, 30:100] = 1
    img = np.repeat((m * 255)[..., None], 3, 2).astype(np.uint8)
    box = CropBox(10.0, -20.0, 110.0, "bbox")  # partly outside the image
    c = crop_mask(m, box, 64)
    ref = crop_square(img, box, 64)[..., 0] / 255.0
    xs = 10.0 + np.arange(64) * 110 / 64
    ys = -20.0 + np.arange(64) * 110 / 64
    inside = ((ys >= -0.5) & (ys <= H - 0.5))[:, None] & ((xs >= -0.5) & (xs <= W - 0.5))[None]
    assert np.allclose(c[inside], ref[inside], atol=1 / 255 + 1e-6)
    assert (c[~inside] == 0).all()  # outside the image is background, not white


def test_read_keypoints_json(tmp_path):
    names = ["back", "beak", "belly"]
    p = tmp_path / "k.json"
    p.write_text(json.dumps({"beak": [10, 20.5], "back": [0, 0]}))
    kp = read_keypoints_json(p, names, 64, 48)
    assert kp.tolist() == [[0, 0, 1], [10, 20.5, 1], [0, 0, 0]]
    p.write_text(json.dumps({"keypoints_2d": {"belly": [63, 47]}}))  # cmr predict --json's layout
    assert read_keypoints_json(p, names, 64, 48)[2].tolist() == [63, 47, 1]


@pytest.mark.parametrize("doc, needle", [
    ('{"tail": [1, 2]}', "unknown keypoint 'tail'"),
    ('{"beak": [100, 2]}', "outside the image"),
    ('{"beak": [1]}', "two finite numbers"),
    ('{"beak": ["a", 2]}', "two finite numbers"),
    ('[1, 2]', "JSON object of named points"),
    ('{beak', "not JSON"),
])
def test_bad_keypoints_files_are_named(tmp_path, doc, needle):
    from cmr_cli.errors import CmrError

    p = tmp_path / "k.json"
    p.write_text(doc)
    with pytest.raises(CmrError, match=needle) as e:
        read_keypoints_json(p, ["back", "beak"], 64, 48)
    assert "k.json" in str(e.value)


# --------------------------------------------------------------------------- the command

@pytest.fixture(scope="module")
def photo(tmp_path_factory):
    """A synthetic photo: a dark ellipse on a textured light background, 160 x 120."""
    d = tmp_path_factory.mktemp("refine")
    rng = np.random.default_rng(0)
    img = (200 + rng.integers(0, 40, (120, 160, 3))).astype(np.uint8)
    yy, xx = np.mgrid[:120, :160]
    body = ((xx - 80) / 50.0) ** 2 + ((yy - 62) / 30.0) ** 2 < 1
    img[body] = (60 + rng.integers(0, 30, (int(body.sum()), 3))).astype(np.uint8)
    Image.fromarray(img).save(d / "bird.png")
    Image.fromarray((body * 255).astype(np.uint8)).save(d / "mask.png")
    return {"dir": d, "img": d / "bird.png", "mask": d / "mask.png", "body": body}


def test_refine_writes_every_output_from_the_refined_mesh(photo, tmp_path, capsys):
    out = tmp_path / "o.npz"
    rc = main(["predict", str(photo["img"]), "-o", str(out), "--model", str(SYNTH_MODEL), "--refine",
               "--bbox", "28,30,132,94", "--json", str(tmp_path / "o.json"), "--preview", str(tmp_path / "o.png"),
               "--refine-steps", "30"])
    assert rc == 0, capsys.readouterr().err
    pred = load_prediction(out)
    doc = json.loads((tmp_path / "o.json").read_text())
    r = doc["refine"]
    assert r == pred.refine
    assert r["steps"] == 30 and r["mask_source"] == "grabcut" and r["keypoints"] is False
    assert r["iou_after"] > r["iou_before"] and r["iou_after"] > 0.7
    assert doc["camera"]["quaternion_wxyz"] == pytest.approx(pred.cam[3:7].tolist(), abs=1e-6)
    # the one pass of the same image differs: the written files follow the fit
    rc = main(["predict", str(photo["img"]), "-o", str(tmp_path / "p.npz"), "--model", str(SYNTH_MODEL),
               "--bbox", "28,30,132,94", "--no-refine"])
    assert rc == 0
    one = load_prediction(tmp_path / "p.npz")
    assert one.refine == {} and not np.allclose(one.verts, pred.verts)
    # a mesh file of the refined prediction has the refined vertices
    rc = main(["predict", str(photo["img"]), "-o", str(tmp_path / "o.ply"), "--model", str(SYNTH_MODEL), "--refine",
               "--bbox", "28,30,132,94", "--refine-steps", "30"])
    assert rc == 0
    import trimesh

    m = trimesh.load(tmp_path / "o.ply", process=False)
    assert len(m.vertices) == pred.num_verts
    # the preview's input panel shows the target's outline (its colour, cyan-blue)
    pv = np.asarray(Image.open(tmp_path / "o.png").convert("RGB")).astype(int)
    cyan = (pv[..., 0] < 60) & (pv[..., 1] > 150) & (pv[..., 2] > 200)
    assert cyan.sum() > 50


def test_refine_with_the_users_mask_and_box(photo, tmp_path, capsys):
    rc = main(["predict", str(photo["img"]), "-o", str(tmp_path / "m.npz"), "--model", str(SYNTH_MODEL), "--refine",
               "--mask", str(photo["mask"]), "--refine-steps", "20"])
    assert rc == 0, capsys.readouterr().err
    assert load_prediction(tmp_path / "m.npz").refine["mask_source"] == "mask"
    rc = main(["predict", str(photo["img"]), "-o", str(tmp_path / "mb.npz"), "--model", str(SYNTH_MODEL), "--refine",
               "--mask", str(photo["mask"]), "--bbox", "20,20,140,100", "--refine-steps", "20"])
    assert rc == 0, capsys.readouterr().err
    p = load_prediction(tmp_path / "mb.npz")
    assert p.crop_from == "bbox" and p.refine["mask_source"] == "mask"


def _refused(capsys, tmp_path, args, *needles):
    rc = main(args)
    err = capsys.readouterr().err.strip()
    assert rc == 1
    assert len(err.splitlines()) == 1 and err.startswith("error:"), err
    for n in needles:
        assert n in err, err
    assert not any(tmp_path.glob("out*")), "nothing is written"


def test_bad_refine_inputs_get_one_line_and_write_nothing(photo, tmp_path, capsys):
    base = ["predict", str(photo["img"]), "-o", str(tmp_path / "out.glb"), "--model", str(SYNTH_MODEL), "--refine"]
    empty = tmp_path / "empty.png"
    Image.fromarray(np.zeros((120, 160), np.uint8)).save(empty)
    _refused(capsys, tmp_path, base + ["--mask", str(empty)], "empty.png", "empty")
    small = tmp_path / "small.png"
    Image.fromarray(np.full((60, 80), 255, np.uint8)).save(small)
    _refused(capsys, tmp_path, base + ["--mask", str(small)], "small.png", "80 x 60")
    corner = np.zeros((120, 160), np.uint8)
    corner[:15, :15] = 255
    off = tmp_path / "off.png"
    Image.fromarray(corner).save(off)
    _refused(capsys, tmp_path, base + ["--mask", str(off), "--bbox", "60,50,150,110"], "off.png", "outside the box")
    kp = tmp_path / "kp.json"
    kp.write_text(json.dumps({"wingtip": [10, 10]}))
    _refused(capsys, tmp_path, base + ["--keypoints", str(kp)], "kp.json", "unknown keypoint 'wingtip'", "Beak")
    kp.write_text(json.dumps({"beak": [500, 10]}))
    _refused(capsys, tmp_path, base + ["--keypoints", str(kp)], "kp.json", "outside the image")
    _refused(capsys, tmp_path, base + ["--keypoints", str(tmp_path / "none.json")], "none.json", "no such")
    _refused(capsys, tmp_path, base[:-1] + ["--no-refine", "--keypoints", str(kp)], "--keypoints is for --refine")
    _refused(capsys, tmp_path, base + ["--refine-steps", "-3"], "--refine-steps")


def test_a_plain_image_falls_back_to_the_one_pass_with_one_warning(tmp_path, capsys):
    plain = tmp_path / "plain.png"
    Image.fromarray(np.full((80, 100, 3), 128, np.uint8)).save(plain)
    rc = main(["predict", str(plain), "-o", str(tmp_path / "p.npz"), "--model", str(SYNTH_MODEL), "--refine"])
    err = capsys.readouterr().err
    assert rc == 0
    warn = [ln for ln in err.splitlines() if "GrabCut" in ln]
    assert len(warn) == 1 and warn[0].startswith("warning:")
    assert load_prediction(tmp_path / "p.npz").refine == {}
    rc = main(["predict", str(plain), "-o", str(tmp_path / "q.npz"), "--model", str(SYNTH_MODEL), "--no-refine"])
    assert rc == 0
    assert np.array_equal(load_prediction(tmp_path / "p.npz").verts, load_prediction(tmp_path / "q.npz").verts)


def test_fit_target_uses_the_users_keypoints_in_crop_coordinates(photo):
    pr_names = ["back", "beak"]
    crop = prepare_image(photo["img"], 64, bbox=np.array([28.0, 30.0, 132.0, 94.0]))
    kpf = photo["dir"] / "kp.json"
    kpf.write_text(json.dumps({"beak": [crop.box.x0 + crop.box.size / 2, crop.box.y0]}))
    ft = fit_target(photo["img"], crop, None, kpf, pr_names, 64)
    assert ft.source == "grabcut" and ft.target.shape == (64, 64)
    assert ft.keypoints[1].tolist() == pytest.approx([0.0, -1.0, 1.0], abs=1e-6)
    assert ft.keypoints[0, 2] == 0
    body = crop_mask(photo["body"].astype(np.uint8), crop.box, 64) > 0.5
    t = ft.target > 0.5
    assert (t & body).sum() / (t | body).sum() > 0.8  # GrabCut finds the ellipse


def test_a_mask_filling_its_box_is_no_target(photo):
    """For a whole image GrabCut's box is the one pass's silhouette's; a mask that fills
    more than MAX_FILL of it is refused with one warning (the one pass is kept)."""
    from cmr_cli.predict.refine import MAX_FILL

    crop = prepare_image(photo["img"], 64)
    box = np.array([28.0, 30.0, 132.0, 94.0])
    ok = fit_target(photo["img"], crop, None, None, [], 64, box=box, max_fill=MAX_FILL)
    assert ok.target is not None and ok.warnings == ()  # the ellipse fills about 0.7 of that box
    refused = fit_target(photo["img"], crop, None, None, [], 64, box=box, max_fill=0.3)
    assert refused.target is None and len(refused.warnings) == 1 and "fills" in refused.warnings[0]
