"""Training on a tiny synthetic collection: finite terms, falling loss, checkpoints,
resume after a kill, the NaN guard and bad input.

SfM cameras come from the collection's ground truth and the mean shape is an icosphere
stretched over the keypoints, so these tests do not depend on ``cmr sfm``.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cmr_cli.data import SfmAnnotations, write_sfm
from cmr_cli.errors import CmrError
from cmr_cli.mesh import symmetric_icosphere
from cmr_cli.render import RasterRenderer
from cmr_cli.train.files import resolve_files
from cmr_cli.train.loop import epoch_batches, run_training, train_step
from cmr_cli.train.objective import Objective
from cmr_cli.train.options import preset_options


class SoftRaster(RasterRenderer):
    """The real renderer (4 faces per pixel); ``poison`` turns its silhouettes into NaN
    (for the NaN guard)."""

    def __init__(self):
        super().__init__(faces_per_pixel=4)
        self.poison = False

    def silhouette(self, verts, faces, size):
        s = super().silhouette(verts, faces, size)
        return s * float("nan") if self.poison else s

    def silhouette_front(self, verts, faces, size):  # what the objective calls when it also textures
        s, front = super().silhouette_front(verts, faces, size)
        return (s * float("nan") if self.poison else s), front


def _sfm_from_gt(folder: Path, split: str) -> Path:
    z = np.load(folder / "gt" / f"{split}.npz")
    out = folder / f"sfm_{split}.mat"
    write_sfm(out, SfmAnnotations(z["rot"], z["scale"], z["trans"], S=z["mean_keypoints3d"].T.copy()))
    return out


def _meanshape(folder: Path, level: int = 2, name: str = "meanshape.npz") -> Path:
    kp = np.load(folder / "gt" / "train.npz")["mean_keypoints3d"]
    m = symmetric_icosphere(level)
    c = (kp.max(0) + kp.min(0)) / 2
    c[0] = 0.0
    out = folder / name
    np.savez(out, verts=m.verts * (kp.max(0) - kp.min(0)) / 2 + c, faces=m.faces, num_indep=m.num_indep,
             num_sym=m.num_sym, face_uvs=m.face_uvs, mirror=m.mirror, kp_shape=kp, subdivisions=level)
    return out


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    d = tmp_path_factory.mktemp("birds")
    r = subprocess.run([sys.executable, "-m", "cmr_cli", "synth", str(d), "--n-train", "16", "--n-test", "8",
                        "--image-size", "80", "--seed", "3", "--workers", "1", "--force"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    _sfm_from_gt(d, "train")
    _meanshape(d)
    return d


def _files(d):
    return resolve_files(d, "train", None, None, None, None, None, True, True)


def _opts(**kw):
    # The paper's quaternion camera head: several tests here reach into its parameters
    # (tests/test_camera_head.py and test_camera_learning.py cover the cpu preset's anchors).
    base = dict(epochs=2, batch_size=8, vis_every=1, save_every=1, log_every=1, image_size=48, mask_size=48,
                tex_render_size=48, uv_height=16, uv_width=32, tex_upconv=2, tex_channels=16, camera_head="quat")
    base.update(kw)
    return preset_options("cpu", **base)


def _model_and_batch(collection, seed=None, **opts):
    """``(topology, options, network, batch of 4 crops)`` on the tiny collection (48 px);
    ``seed`` seeds the network's initialisation."""
    from cmr_cli.data.dataset import CropSettings, collate_crops
    from cmr_cli.train.data import load_meanshape_topology, load_training_data
    from cmr_cli.train.loop import build_model, fit_camera_anchors

    f = _files(collection)
    data = load_training_data(f)
    topo, _ = load_meanshape_topology(f.meanshape)
    o = _opts(**opts)
    if seed is not None:
        torch.manual_seed(seed)
    net = build_model(o, topo, data.spec.num_keypoints)
    if o.camera_head == "anchors":  # as a new run fits them
        fit_camera_anchors(net, np.asarray(data.sfm.rot)[data.indices], seed=o.seed)
    ds = data.crops(f.images, CropSettings(48))
    return topo, o, net, collate_crops([ds[i] for i in range(4)])


def test_files_found_in_collection(collection):
    f = _files(collection)
    assert f.annotations.name == "train.mat" and f.sfm.name == "sfm_train.mat"
    assert f.meanshape.name == "meanshape.npz" and f.category.endswith("category.json")
    assert f.gt_dir == collection / "gt"


def test_steps_finite_and_loss_falls(collection):
    """Four steps on one batch: every term finite, and the total loss goes down."""
    topo, opts, net, batch = _model_and_batch(collection, 0, lr=1e-4)
    obj = Objective(topo, opts.loss_weights, "l1-ssim", "sfm", 48, 48, SoftRaster())
    optim = torch.optim.Adam(net.parameters(), lr=1e-4)
    totals = []
    for _ in range(4):
        r = train_step(net, obj, optim, batch, opts)
        assert r.applied
        # the cpu preset's full weights (its outline chamfer at the weight it ramps up to)
        assert set(r.terms) == {"kp", "mask", "cam", "deform", "smooth", "vert2kp", "tex", "tex_dt", "mask_chamfer",
                                "normal"}
        assert all(math.isfinite(v) for v in r.terms.values()), r.terms
        totals.append(r.total)
    assert totals[-1] < 0.9 * totals[0], totals


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_gradient_with_finite_loss_is_not_applied(collection, bad):
    """A NaN or Inf in one parameter's gradient (the loss itself finite) skips the step:
    nothing moves and the outcome names the gradient; the next clean step applies."""
    topo, opts, net, batch = _model_and_batch(collection, 0, lr=1e-4)
    obj = Objective(topo, opts.loss_weights, "l1-ssim", "sfm", 48, 48, SoftRaster())
    optim = torch.optim.Adam(net.parameters(), lr=1e-4)
    p = net.cam_predictor.quat.weight
    hook = p.register_hook(lambda g: g.index_fill(0, torch.tensor([1]), bad))
    before = {k: v.clone() for k, v in net.state_dict().items()}
    r = train_step(net, obj, optim, batch, opts)
    assert not r.applied and r.bad_terms == ("gradient",) and math.isfinite(r.total)
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items() if "running" not in k
               and "num_batches" not in k)
    assert all(q.grad is None for q in net.parameters())
    hook.remove()
    assert train_step(net, obj, optim, batch, opts).applied
    assert not torch.equal(before["cam_predictor.quat.weight"], net.cam_predictor.quat.weight)


@pytest.mark.parametrize("fused", [True, False])
def test_all_finite_check(monkeypatch, fused):
    """The gradient check, with torch's fused kernel and with the fallback norms: NaN and
    +-Inf anywhere are found, huge finite values are not, and nothing is changed."""
    from cmr_cli.train import step as loop

    norms = []
    real_norm = torch._foreach_norm
    monkeypatch.setattr(torch, "_foreach_norm", lambda *a: norms.append(1) or real_norm(*a))
    if not fused:
        def missing(*a):
            raise NotImplementedError
        monkeypatch.setattr(torch, "_amp_foreach_non_finite_check_and_unscale_", missing)
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)  # not the dtype the fused kernel takes
    try:
        _check_all_finite(loop, fused, norms)
    finally:
        torch.set_default_dtype(before)


def _check_all_finite(loop, fused, norms):
    good = [torch.randn(50, dtype=torch.float32), torch.randn(3, 4), torch.full((2,), 3e38),
            torch.empty(0)]
    copies = [t.clone() for t in good]
    assert loop._all_finite(good) and loop._all_finite([])
    assert all(torch.equal(a, b) for a, b in zip(good, copies))
    for bad in (float("nan"), float("inf"), -float("inf")):
        for k in range(len(good)):
            ts = [t.clone() for t in good]
            if ts[k].numel():
                ts[k].view(-1)[-1] = bad
                assert not loop._all_finite(ts), (bad, k)
    assert bool(norms) != fused  # the fused kernel ran, or else the fallback


def test_texture_terms_do_not_reach_shape_or_camera(collection):
    from cmr_cli.losses import LossWeights

    topo, opts, net, b = _model_and_batch(collection)
    w = LossWeights(kp=0, mask=0, cam=0, deform=0, smooth=0, vert2kp=0, tex=1.0, tex_dt=1.0)
    obj = Objective(topo, w, "l1-ssim", "pred", 48, 48, SoftRaster())
    out = net(b.image)
    res = obj(out, b.image, b.mask, b.keypoints, b.camera)
    res.total.backward()
    assert net.shape_predictor.pred_layer.weight.grad is None or net.shape_predictor.pred_layer.weight.grad.abs().sum() == 0
    assert net.cam_predictor.quat.weight.grad is None or net.cam_predictor.quat.weight.grad.abs().sum() == 0
    assert net.mean_free.grad is None or net.mean_free.grad.abs().sum() == 0
    assert net.texture_predictor.final.weight.grad.abs().sum() > 0


def test_data_order_is_a_function_of_seed_and_epoch():
    a = epoch_batches(20, 8, 0, 3)
    assert a == epoch_batches(20, 8, 0, 3) and a != epoch_batches(20, 8, 0, 4)
    assert len(a) == 2 and all(len(b) == 8 for b in a) and len({i for b in a for i in b}) == 16


def _steps(run):
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return {x["step"]: x for x in lines if x["type"] == "step"}


@pytest.fixture(scope="module")
def base_run(collection, tmp_path_factory):
    """Two epochs (four steps) of training, shared by the tests below (do not modify it)."""
    run = tmp_path_factory.mktemp("base") / "run"
    r = run_training(_files(collection), _opts(), run, renderer=SoftRaster(), show_progress=False,
                     log=lambda s: None)
    assert r.steps == 4 and r.epochs == 2 and r.nan_skipped == 0
    return run


def test_run_folder(base_run):
    assert (base_run / "epoch_0001.pt").is_file() and (base_run / "epoch_0002.pt").is_file()
    assert sorted(p.name for p in (base_run / "vis").iterdir()) == ["epoch_0001.png", "epoch_0002.png"]
    steps = _steps(base_run)
    assert sorted(steps) == [1, 2, 3, 4]
    assert all(math.isfinite(x["loss"]) for x in steps.values())
    opts = json.loads((base_run / "options.json").read_text())
    assert opts["texture_loss"] == "l1-ssim" and opts["backbone"] == "random"
    from PIL import Image

    assert Image.open(base_run / "vis" / "epoch_0002.png").size == (5 * 128, 4 * 128 + 48)  # 128 px cells, titles, key


@pytest.mark.parametrize("epochs,max_steps,grids", [
    (2, 3, ["epoch_0001.png", "step_0000003.png"]),  # stopped inside epoch 2
    (4, 4, ["epoch_0001.png", "step_0000004.png"]),  # stopped at the end of epoch 2, which drew no grid
    (4, 6, ["epoch_0001.png", "epoch_0003.png"]),  # stopped at the end of epoch 3, which drew one
    (3, 6, ["epoch_0001.png", "epoch_0003.png"]),  # the whole run: its last epoch's grid only
])
def test_a_step_budget_stop_draws_the_final_grid(collection, tmp_path, epochs, max_steps, grids):
    """Stopped by --max-steps where no epoch grid was drawn: the final model's grid is
    vis/step_NNNNNNN.png, once (2 steps per epoch; grids after epoch 1, every 3 and the last)."""
    run = tmp_path / "run"
    r = run_training(_files(collection), _opts(epochs=epochs, max_steps=max_steps, vis_every=3, save_every=0),
                     run, renderer=SoftRaster(), show_progress=False, log=lambda s: None)
    assert r.steps == max_steps
    assert sorted(p.name for p in (run / "vis").iterdir()) == grids


def test_resume_after_kill(collection, base_run, tmp_path):
    """Killed in the middle of epoch 2 (just after a mid-epoch checkpoint), then resumed: the
    remaining batches are the uninterrupted run's, and the first resumed step starts from
    exactly the saved weights and optimiser state."""
    from cmr_cli.checkpoint import load_checkpoint
    from cmr_cli.data.dataset import CropSettings, collate_crops
    from cmr_cli.model import CMRNet, MeshTopology, ModelConfig
    from cmr_cli.train.data import load_training_data

    f = _files(collection)
    killed = tmp_path / "killed"
    with pytest.raises(KeyboardInterrupt):
        run_training(f, _opts(checkpoint_every_steps=3, save_every=100, vis_every=100), killed, renderer=SoftRaster(),
                     show_progress=False, log=lambda s: None, stop_after_steps=3)
    ck = load_checkpoint(killed / "latest.pt")
    assert (ck.train_state["epoch"], ck.train_state["batch"], ck.train_state["step"]) == (1, 1, 3)
    assert ck.optimizer["state"][0]["step"] == 3
    with pytest.raises(CmrError, match="another run"):
        run_training(f, _opts(), killed, renderer=SoftRaster(), show_progress=False, log=lambda s: None)

    # What step 4 should see: the saved weights on batch 1 of epoch 1 (0-based).
    data = load_training_data(f)
    net = CMRNet(ModelConfig.from_dict(ck.model_config), MeshTopology.from_dict(ck.mesh))
    net.load_state_dict(ck.model)
    opts = _opts()
    ds = data.crops(f.images, CropSettings(48, train=True, seed=opts.seed))
    ds.set_epoch(1)
    pos = epoch_batches(len(ds), 8, opts.seed, 1)[1]
    b = collate_crops([ds[i] for i in pos])
    obj = Objective(net.mesh, opts.loss_weights, "l1-ssim", opts.render_camera, 48, 48, SoftRaster())
    with torch.no_grad():
        want = float(obj(net.train()(b.image), b.image, b.mask, b.keypoints, b.camera).total)

    with pytest.raises(CmrError, match="lr cannot be changed"):
        run_training(f, None, killed, resume=True, resume_overrides={"lr": 1.0}, renderer=SoftRaster(),
                     show_progress=False, log=lambda s: None)
    r2 = run_training(f, None, killed, resume=True, renderer=SoftRaster(), show_progress=False,
                      log=lambda s: None)
    assert r2.steps == 4
    resumed, full = _steps(killed), _steps(base_run)
    assert sorted(resumed) == [1, 2, 3, 4]
    assert [resumed[k]["images"] for k in range(1, 5)] == [full[k]["images"] for k in range(1, 5)]
    assert resumed[4]["images"] == b.index.tolist()
    assert resumed[4]["loss"] == pytest.approx(want, rel=1e-5)
    assert load_checkpoint(killed / "latest.pt").optimizer["state"][0]["step"] == 4


def test_nan_guard_stops_and_keeps_checkpoint(collection, base_run, tmp_path):
    import shutil

    run = tmp_path / "nan"
    run.mkdir()
    for name in ("latest.pt", "options.json", "metrics.jsonl"):
        shutil.copyfile(base_run / name, run / name)
    before = (run / "latest.pt").read_bytes()
    bad = SoftRaster()
    bad.poison = True
    msgs = []
    with pytest.raises(CmrError, match="diverged: 2 steps in a row"):
        run_training(_files(collection), None, run, resume=True, resume_overrides={"epochs": 3, "max_nan_steps": 2},
                     renderer=bad,
                     show_progress=False, log=msgs.append)
    assert (run / "latest.pt").read_bytes() == before
    nan_lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()
                 if json.loads(x)["type"] == "nan"]
    # The texture term composites with the mask term's silhouette, so the NaN reaches it too.
    assert [x["bad"] for x in nan_lines] == [["mask", "tex"], ["mask", "tex"]]


def test_bad_inputs(collection, base_run, tmp_path):
    f = _files(collection)
    quiet = dict(renderer=SoftRaster(), show_progress=False, log=lambda s: None)
    # SfM of another length.
    z = np.load(collection / "gt" / "train.npz")
    short = tmp_path / "short.mat"
    write_sfm(short, SfmAnnotations(z["rot"][:5], z["scale"][:5], z["trans"][:5]))
    with pytest.raises(CmrError, match="5 cameras but the annotation file has 16"):
        run_training(resolve_files(collection, "train", None, None, short, None, None, True, True), _opts(),
                     tmp_path / "r1", **quiet)
    assert not (tmp_path / "r1").exists()
    # A category that does not match.
    with pytest.raises(CmrError, match="keypoints"):
        run_training(resolve_files(collection, "train", None, None, None, None, "aeroplane", True, True), _opts(),
                     tmp_path / "r2", **quiet)
    # Resume with a mean shape of another subdivision: refused, the run untouched.
    before = (base_run / "latest.pt").read_bytes()
    ms1 = tmp_path / "ms1.npz"
    m = symmetric_icosphere(1)
    np.savez(ms1, verts=m.verts, faces=m.faces, num_indep=m.num_indep, num_sym=m.num_sym, face_uvs=m.face_uvs,
             mirror=m.mirror, kp_shape=np.zeros((15, 3)), subdivisions=1)
    f1 = resolve_files(collection, "train", None, None, None, ms1, None, True, True)
    with pytest.raises(CmrError, match="subdivision 1"):
        run_training(f1, None, base_run, resume=True, resume_overrides={"epochs": 3}, **quiet)
    assert (base_run / "latest.pt").read_bytes() == before
    # A mean shape whose keypoint count is not the category's.
    ms2 = tmp_path / "ms2.npz"
    np.savez(ms2, verts=m.verts, faces=m.faces, num_indep=m.num_indep, num_sym=m.num_sym, face_uvs=m.face_uvs,
             mirror=m.mirror, kp_shape=np.zeros((8, 3)), subdivisions=1)
    with pytest.raises(CmrError, match="8 keypoints"):
        run_training(resolve_files(collection, "train", None, None, None, ms2, None, True, True), _opts(),
                     tmp_path / "r4", **quiet)
    # --resume with nothing to resume; --resume with --overwrite.
    with pytest.raises(CmrError, match="no latest.pt"):
        run_training(f, _opts(), tmp_path / "empty", resume=True, **quiet)
    with pytest.raises(CmrError, match="exclude"):
        run_training(f, _opts(), base_run, resume=True, overwrite=True, **quiet)


def test_evaluate_checkpoint_on_test_split(collection, base_run, tmp_path):
    from cmr_cli.commands.evaluate import print_scores
    from cmr_cli.train.evaluation import evaluate_checkpoint
    from cmr_cli.train.plot import plot_curves

    f = resolve_files(collection, "test", None, None, None, None, None, False, False)
    assert f.gt_dir == collection / "gt" and f.sfm is None
    res = evaluate_checkpoint(base_run / "latest.pt", f, device="cpu", batch_size=8, max_3d=2,
                              renderer=SoftRaster())
    assert res["num_images"] == 8 and set(res["grid"]) == {"full/pred", "mean/pred"}
    for v in res["grid"].values():
        assert 0 <= v["mean_iou"] <= 1 and 0 <= v["pck@0.1"] <= v["pck@0.15"] <= 1 and len(v["curve"]) == 50
    assert 0 <= res["rotation"]["median_deg"] <= 180
    s3 = res["shape3d"]
    assert s3["num_images"] == 2 and all(0 <= s3[s]["voxel_iou"] <= 1 and s3[s]["chamfer"] > 0
                                         for s in ("full", "mean"))
    json.dumps(res)
    print_scores(res)
    plot_curves(tmp_path / "curve.png", res["iou_thresholds"], {k: v["curve"] for k, v in res["grid"].items()})
    from PIL import Image

    assert Image.open(tmp_path / "curve.png").size == (640, 480 + 30)  # axes, then one legend row
    # A split with SfM cameras adds the SfM-camera rows.
    _sfm_from_gt(collection, "test")
    f2 = resolve_files(collection, "test", None, None, None, None, None, False, False)
    res2 = evaluate_checkpoint(base_run / "latest.pt", f2, device="cpu", max_3d=0, renderer=SoftRaster())
    assert set(res2["grid"]) == {"full/pred", "full/sfm", "mean/pred", "mean/sfm"}
    (collection / "sfm_test.mat").unlink()
    # Another category's annotations are refused.
    with pytest.raises(CmrError, match="keypoints"):
        evaluate_checkpoint(base_run / "latest.pt", resolve_files(collection, "test", None, None, None, None,
                                                                  "aeroplane", False, False),
                            device="cpu", renderer=SoftRaster())


def test_texture_render_reuses_the_mask_silhouette_exactly(collection):
    """The texture term's render, which takes the mask term's silhouette as its alpha,
    equals a textured render of the same (detached) vertices made from scratch."""
    from cmr_cli.render import to_render_ndc

    topo, opts, net, b = _model_and_batch(collection, 2)
    out = net(b.image)
    for mode in ("sfm", "pred", "both"):
        obj = Objective(topo, opts.loss_weights, "l1-ssim", mode, 48, 48, SoftRaster())
        res = obj(out, b.image, b.mask, b.keypoints, b.camera)
        cam = out.cam if mode == "pred" else b.camera
        ref, _ = obj.renderer.textured(to_render_ndc(out.verts.detach(), cam.detach(), 48), obj.faces, obj.face_uvs,
                                       out.uv_image, 48)
        torch.testing.assert_close(res.tex_pred, ref, rtol=0, atol=0)
    with pytest.raises(ValueError, match="render_camera"):
        Objective(topo, opts.loss_weights, "l1-ssim", "camera", 48, 48, SoftRaster())


def test_render_camera_both_splits_shape_and_camera_gradients(collection):
    """``both``: the shape gets exactly the SfM-camera gradients of the keypoint and mask
    terms, the predicted camera exactly the gradients it gets with ``pred``."""
    from cmr_cli.losses import LossWeights

    topo, opts, net, b = _model_and_batch(collection, 1)
    w = LossWeights(kp=30.0, mask=2.0, cam=0, deform=0, smooth=0, vert2kp=0, tex=0, tex_dt=0)
    out = net(b.image, texture=False)
    # Perturb the camera so the predicted and SfM cameras differ clearly.
    cam = (out.cam + torch.tensor([0.05, 0.03, -0.02, 0.0, 0.0, 0.0, 0.0])).detach().requires_grad_(True)
    verts = out.verts.detach().requires_grad_(True)
    kp3d = out.kp3d.detach().requires_grad_(True)
    o = out._replace(cam=cam, verts=verts, kp3d=kp3d)

    def grads(mode):
        obj = Objective(topo, w, "l1-ssim", mode, 48, 48, SoftRaster())
        res = obj(o, b.image, b.mask, b.keypoints, b.camera)
        return torch.autograd.grad(res.total, (verts, kp3d, cam), allow_unused=True)

    gb, gs, gp = grads("both"), grads("sfm"), grads("pred")
    assert gs[2] is None or gs[2].abs().sum() == 0  # sfm: the camera learns nothing from kp/mask
    torch.testing.assert_close(gb[0], gs[0], rtol=1e-5, atol=1e-8)
    torch.testing.assert_close(gb[1], gs[1], rtol=1e-5, atol=1e-8)
    torch.testing.assert_close(gb[2], gp[2], rtol=1e-5, atol=1e-8)
    assert gb[2].abs().sum() > 0


def test_make_optimizer_follows_the_checkpoint_implementation(collection):
    """Fused Adam by default where torch has it; a resumed run gets its checkpoint's choice
    (a GradScaler checks the implementation, and the two round differently)."""
    from cmr_cli.train.data import load_meanshape_topology
    from cmr_cli.train.loop import build_model, make_optimizer

    topo, _ = load_meanshape_topology(_files(collection).meanshape)
    opts = _opts()
    net = build_model(opts, topo, 15)
    fused = make_optimizer(net, opts)
    plain = make_optimizer(net, opts, fused=False)
    assert fused.param_groups[0]["fused"] is True
    assert not plain.param_groups[0]["fused"]
    again = make_optimizer(net, opts, bool(plain.state_dict()["param_groups"][0].get("fused")))
    assert not again.param_groups[0]["fused"]
    assert [g["lr"] for g in fused.param_groups] == [opts.lr, opts.lr * opts.vert2kp_lr_mult]


def test_the_trunk_learns_at_its_own_rate_or_not_at_all(collection):
    """--trunk-lr-mult: the ResNet trunk in a group of its own at lr * mult; 0 leaves it out."""
    from dataclasses import replace

    from cmr_cli.train.data import load_meanshape_topology
    from cmr_cli.train.loop import build_model, make_optimizer

    topo, _ = load_meanshape_topology(_files(collection).meanshape)
    net = build_model(_opts(), topo, 15)
    trunk = {id(p) for n, p in net.named_parameters() if n.startswith("encoder.resnet.")}
    everything = {id(p) for p in net.parameters()}
    slow = make_optimizer(net, replace(_opts(), trunk_lr_mult=0.1))
    assert len(slow.param_groups) == 3
    assert {id(p) for p in slow.param_groups[2]["params"]} == trunk
    assert slow.param_groups[2]["lr"] == pytest.approx(_opts().lr * 0.1)
    assert {id(p) for g in slow.param_groups for p in g["params"]} == everything
    frozen = make_optimizer(net, replace(_opts(), trunk_lr_mult=0.0))
    held = {id(p) for g in frozen.param_groups for p in g["params"]}
    assert held == everything - trunk and len(frozen.param_groups) == 2


def test_weight_decay_shrinks_the_layers_weights_only(collection):
    """--weight-decay: decoupled (a step of zero gradient multiplies a decayed weight by
    1 - lr * wd exactly) and only on the conv and linear weights; the mean shape, the
    keypoint assignment and biases are unchanged by such a step."""
    from dataclasses import replace

    from cmr_cli.train.data import load_meanshape_topology
    from cmr_cli.train.loop import build_model, make_optimizer

    topo, _ = load_meanshape_topology(_files(collection).meanshape)
    net = build_model(_opts(), topo, 15)
    names = {id(p): n for n, p in net.named_parameters()}
    for trunk_mult in (1.0, 0.1):
        opts = replace(_opts(), weight_decay=0.01, trunk_lr_mult=trunk_mult, lr=1e-3)
        opt = make_optimizer(net, opts)
        decayed = {names[id(p)] for g in opt.param_groups if g["weight_decay"] > 0 for p in g["params"]}
        assert "encoder.enc_fc.0.weight" in decayed and "shape_predictor.pred_layer.weight" in decayed
        assert "encoder.resnet.conv1.weight" in decayed
        assert not decayed & {"mean_free", "vert2kp_logits", "shape_predictor.pred_layer.bias"}
        assert all(n.endswith(".weight") for n in decayed)
        before = {n: p.detach().clone() for n, p in net.named_parameters()}
        for p in net.parameters():
            p.grad = torch.zeros_like(p)
        opt.step()
        lrs = {id(p): g["lr"] for g in opt.param_groups for p in g["params"]}
        for n, p in net.named_parameters():
            want = before[n] * (1 - lrs[id(p)] * 0.01) if n in decayed else before[n]
            torch.testing.assert_close(p.detach(), want, atol=1e-7, rtol=1e-6, msg=n)
    plain = make_optimizer(net, _opts())  # no decay: the groups of before, none decaying
    assert len(plain.param_groups) == 2 and all(g["weight_decay"] == 0 for g in plain.param_groups)


def test_resumed_horizon_follows_a_changed_budget():
    """The schedule's horizon on entry: a new run's last step; a resume under the same
    --max-minutes keeps the saved horizon; a larger budget re-estimates it from the saved
    pace (not past the old one, where the schedule would already be over); no budget any
    more: the last step."""
    from types import SimpleNamespace

    from cmr_cli.train.loop import Trainer

    def horizon(saved_budget, budget, step=1000, seconds=600.0, saved_horizon=1100, total=100_000):
        t = Trainer.__new__(Trainer)
        t.opts = SimpleNamespace(max_minutes=budget)
        t.ckpt = None if saved_budget == "new" else SimpleNamespace(
            train_state={"horizon": saved_horizon, "step": step, "seconds": seconds},
            options={"train": {"max_minutes": saved_budget}})
        t.step, t.elapsed0, t.total_steps = (0, 0.0, total) if t.ckpt is None else (step, seconds, total)
        return t.resumed_horizon()

    assert horizon("new", 10.0) == 100_000
    assert horizon(11.0, 11.0) == 1100                 # the same run, continued
    assert horizon(11.0, 30.0) == 1000 + 2000          # 1000 steps in 600 s; 1200 s left
    assert horizon(11.0, 30.0, total=2500) == 2500     # capped by the last step
    assert horizon(11.0, 5.0) == 1001                  # already past a smaller budget
    assert horizon(11.0, None) == 100_000
