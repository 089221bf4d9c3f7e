"""CUDA against the CPU: the renderer, the losses, the model, the checkpoint
codec, ``cmr evaluate`` and ``cmr predict`` give the same answers on both devices.

Every test here is marked ``cuda`` (``pytest -m cuda``) and is skipped without a CUDA
device. ``CMR_CUDA_TEST_DEVICE=cpu`` runs the same comparisons CPU against CPU, a check of
the tests themselves that needs no GPU (``benchmarks/device_check.py --device cpu`` does
that in CI, so these tests cannot rot unseen).

Tolerances, and why:

- float64 (renderer, losses, model): the devices differ only in the order of sums, so
  values and gradients agree to ``1e-9`` relative (about 1e7 ulps of slack: products of a
  few thousand terms, no discrete choice flips in float64 on these inputs).
- float32 renderer: soft silhouettes within ``1e-4`` absolute (the CPU's own float32 vs
  float64 gap, ``tests/test_render.py``); hard decisions (front face, coverage) may flip
  at near-ties, so at most 0.1% of the pixels may differ by more than ``1e-3``;
  gradients within 1% in relative L2 norm.
- float32 model: cuDNN runs float32 convolutions in TF32 by default (10-bit mantissa,
  ~5e-4 relative per product), so outputs and gradients agree to 2% in relative L2
  norm per tensor (about 10x the error of 20 TF32 layers in a row).
- ``cmr predict`` (float32, TF32 as a user gets it): the predicted vertices within
  ``5e-3`` of the mesh's size and the camera within ``5e-3``; the GLB's vertices within
  ``5e-3`` of the bounding-box diagonal of each other (nearest-neighbour distance both
  ways: xatlas may cut the atlas differently when the shape moves by rounding), with the
  same number of triangles. A device bug moves things by far more.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from cmr_cli.camera import project_with_depth, quat_normalize
from cmr_cli.mesh import symmetric_icosphere

DEVICE = os.environ.get("CMR_CUDA_TEST_DEVICE", "cuda")
ROOT = Path(__file__).resolve().parents[1]
SHIPPED_MODEL = ROOT / "models" / "synth-birds-cpu.pt"
EXAMPLE = ROOT / "examples" / "images" / "bird-1.jpg"

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(DEVICE.startswith("cuda") and not torch.cuda.is_available(),
                                 reason="no CUDA device (CMR_CUDA_TEST_DEVICE=cpu compares CPU with CPU)")]


def dev() -> torch.device:
    return torch.device(DEVICE)


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """``||a - b|| / max(||b||, 1e-30)`` (L2 over all entries, on the CPU, float64)."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def assert_rel(a, b, tol: float, what: str):
    e = rel_err(a, b)
    assert e <= tol, f"{what}: relative L2 error {e:.3g} > {tol:g}"


# --------------------------------------------------------------------------- renderer

def _scene(dtype, level=3, batch=3, seed=0):
    """Projected icospheres ``(B, V, 3)`` under random cameras, a bumpy radius so faces
    overlap in depth, their faces, UVs and a random ``(B, 3, 16, 32)`` texture (CPU)."""
    g = torch.Generator().manual_seed(seed)
    m = symmetric_icosphere(level)
    v = torch.as_tensor(m.verts, dtype=torch.float64)
    r = 1 + 0.2 * torch.sin(3 * v[:, 0]) * torch.cos(2 * v[:, 1])
    v = v * r[:, None]
    cams = torch.cat([torch.full((batch, 1), 0.7, dtype=torch.float64),
                      torch.randn(batch, 2, generator=g, dtype=torch.float64) * 0.05,
                      quat_normalize(torch.randn(batch, 4, generator=g, dtype=torch.float64))], dim=1)
    pv = project_with_depth(v[None].expand(batch, -1, -1), cams).to(dtype).contiguous()
    tex = torch.rand(batch, 3, 16, 32, generator=g, dtype=torch.float64).to(dtype)
    return pv, torch.as_tensor(m.faces), torch.as_tensor(m.face_uvs, dtype=dtype), tex


def _render_all(pv, faces, uvs, tex, size, chunk_size, device):
    """Outputs and input gradients of the renderer's four paths on ``device`` (CPU copies)."""
    from cmr_cli.render import (RasterSettings, ShadingSettings, rasterize, render_silhouette, render_textured,
                                soft_silhouette)

    s = RasterSettings(size, faces_per_pixel=4, chunk_size=chunk_size)
    v = pv.to(device).requires_grad_(True)
    t = tex.to(device).requires_grad_(True)
    f, uv = faces.to(device), uvs.to(device)
    g = torch.Generator().manual_seed(1)
    out = {}
    sil = render_silhouette(v, f, s)
    frags = rasterize(v, f, s)
    soft = soft_silhouette(frags, s.sigma)
    r = render_textured(v, f, uv, t, s, shading=ShadingSettings("lambert"))
    out.update(sil=sil, soft=soft, image=r.image, alpha=r.alpha, depth=r.depth, normals=r.normals,
               hard=(frags.pix_to_face[..., 0] >= 0).to(pv.dtype))
    w = {k: torch.rand(x.shape, generator=g, dtype=torch.float64).to(device=device, dtype=x.dtype)
         for k, x in out.items() if k in ("sil", "soft", "image")}
    loss = sum((out[k] * w[k]).sum() for k in w)
    gv, gt = torch.autograd.grad(loss, (v, t))
    res = {k: x.detach().cpu() for k, x in out.items()}
    res["grad_verts"], res["grad_texture"] = gv.cpu(), gt.cpu()
    return res


@pytest.mark.parametrize("chunk_size", [None, 4096], ids=["default-chunks", "many-chunks"])
def test_renderer_float64_matches_cpu(chunk_size):
    """Silhouettes (fused and from fragments), textured image, alpha, depth, normals and the
    gradients to the vertices and the texture: equal to 1e-9 (float64); ``many-chunks``
    makes the chunk plan split each call into many pieces on both devices."""
    scene = _scene(torch.float64)
    ref = _render_all(*scene, 64, chunk_size, torch.device("cpu"))
    got = _render_all(*scene, 64, chunk_size, dev())
    for k in ref:
        torch.testing.assert_close(got[k], ref[k], rtol=1e-9, atol=1e-9, msg=lambda m, k=k: f"{k}: {m}")
    assert ref["hard"].mean() > 0.1 and ref["grad_verts"].abs().sum() > 0  # a real scene


def test_renderer_float32_matches_cpu():
    """The training dtype at the paper's render size: see the module doc's tolerances."""
    scene = _scene(torch.float32, batch=2)
    ref = _render_all(*scene, 128, None, torch.device("cpu"))
    got = _render_all(*scene, 128, None, dev())
    for k in ("sil", "soft"):
        d = (got[k] - ref[k]).abs().max().item()
        assert d <= 1e-4, f"{k}: max difference {d:.3g} > 1e-4"
    for k in ("image", "alpha", "depth", "normals", "hard"):
        frac = ((got[k] - ref[k]).abs() > 1e-3).float().mean().item()
        assert frac <= 1e-3, f"{k}: {frac:.2%} of the entries differ by more than 1e-3"
    for k in ("grad_verts", "grad_texture"):
        assert_rel(got[k], ref[k], 1e-2, k)


# --------------------------------------------------------------------------- losses

def _loss_terms(device, dtype):
    """Every term of :mod:`cmr_cli.losses` (l1-ssim texture loss) on fixed random inputs,
    and the gradients of their weighted sum to the inputs (CPU copies)."""
    from cmr_cli.losses import (LossWeights, camera_loss, deform_loss, dt_barrier_batch, keypoint_loss,
                                l1_ssim_loss, mask_loss, smoothness_loss, texture_dt_loss, vert2kp_entropy,
                                weighted_total)
    from cmr_cli.mesh import Laplacian

    g = torch.Generator().manual_seed(0)
    m = symmetric_icosphere(2)
    B, K, V, S = 4, 15, len(m.verts), 64

    def rnd(*shape, scale=1.0):
        return (torch.rand(*shape, generator=g, dtype=torch.float64) * scale).to(device=device, dtype=dtype)

    yy, xx = torch.meshgrid(torch.linspace(-1, 1, S), torch.linspace(-1, 1, S), indexing="ij")
    true_mask = ((xx / 0.6) ** 2 + (yy / 0.4) ** 2 < 1).to(device=device, dtype=dtype).expand(B, S, S)
    inputs = dict(kp=rnd(B, K, 2) * 2 - 1, cam=torch.cat([rnd(B, 3), rnd(B, 4) - 0.5], 1),
                  delta=rnd(B, V, 3, scale=0.1), verts=torch.as_tensor(m.verts).to(device, dtype)[None] + rnd(B, V, 3,
                                                                                                          scale=0.1),
                  logits=rnd(K, V), mask=rnd(B, S, S), image=rnd(B, 3, S, S), flow=rnd(B, 16, 32, 2) * 2 - 1)
    kp_gt = torch.cat([rnd(B, K, 2) * 2 - 1, (rnd(B, K, 1) > 0.3).to(dtype)], -1)
    cam_gt = torch.cat([rnd(B, 3), rnd(B, 4) - 0.5], 1)
    img_gt = rnd(B, 3, S, S)
    for x in inputs.values():
        x.requires_grad_(True)
    lap = Laplacian(m.verts, m.faces).to(device)
    dt = dt_barrier_batch(true_mask)
    assert dt.device == true_mask.device
    terms = {"kp": keypoint_loss(inputs["kp"], kp_gt), "mask": mask_loss(inputs["mask"], true_mask),
             "cam": camera_loss(inputs["cam"], cam_gt), "deform": deform_loss(inputs["delta"]),
             "smooth": smoothness_loss(lap, inputs["verts"]),
             "vert2kp": vert2kp_entropy(torch.softmax(inputs["logits"], -1)),
             "tex": l1_ssim_loss(inputs["image"], img_gt, true_mask),
             "tex_dt": texture_dt_loss(inputs["flow"], dt)}
    total = weighted_total(terms, LossWeights())
    grads = torch.autograd.grad(total, list(inputs.values()))
    out = {k: v.detach().cpu() for k, v in terms.items()}
    out["total"] = total.detach().cpu()
    out.update({f"grad_{k}": gr.cpu() for k, gr in zip(inputs, grads)})
    return out


def test_losses_match_cpu():
    """The eight terms, their weighted total and its gradients: 1e-9 relative (float64);
    float32 to 1e-4 (SSIM's windowed sums are the longest reductions)."""
    for dtype, tol in ((torch.float64, 1e-9), (torch.float32, 1e-4)):
        ref, got = _loss_terms(torch.device("cpu"), dtype), _loss_terms(dev(), dtype)
        for k in ref:
            assert_rel(got[k], ref[k], tol, f"{k} ({dtype})")
        assert all(torch.isfinite(v).all() for v in ref.values())


# --------------------------------------------------------------------------- model

def _model_pass(device, dtype, cfg_kw, state=None):
    """Forward (train mode, batch statistics) and backward of a CMRNet on ``device``:
    outputs and every parameter's gradient (CPU copies), and the state it started from."""
    from cmr_cli.model import CMRNet, MeshTopology, ModelConfig

    torch.manual_seed(0)
    net = CMRNet(ModelConfig(**cfg_kw), MeshTopology.from_symmetric_mesh(symmetric_icosphere(2), 2))
    if state is not None:
        net.load_state_dict(state)
    state = {k: v.clone() for k, v in net.state_dict().items()}
    net = net.to(device=device, dtype=dtype).train()
    g = torch.Generator().manual_seed(2)
    x = torch.rand(4, 3, cfg_kw["image_size"], cfg_kw["image_size"], generator=g, dtype=torch.float64)
    out = net(x.to(device=device, dtype=dtype))
    w = torch.rand(out.uv_image.shape, generator=g, dtype=torch.float64).to(device=device, dtype=dtype)
    loss = out.verts.pow(2).sum() + out.cam.sum() + out.kp3d.sum() + (out.uv_image * w).sum() + out.tex_flow.sum()
    loss.backward()
    res = {f"out.{k}": v.detach().cpu() for k, v in out._asdict().items() if torch.is_tensor(v)}
    res.update({f"grad.{n}": p.grad.detach().cpu() for n, p in net.named_parameters()})
    return res, state


MODEL_64 = dict(image_size=64, uv_height=32, uv_width=64, tex_upconv=3, tex_channels=64, num_keypoints=15)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
def test_model_forward_backward_matches_cpu(dtype):
    """CMRNet forward and backward from the same weights: float64 to 1e-9 relative per
    tensor; float32 (TF32 convolutions on CUDA) to 2% (module doc)."""
    tol = 1e-9 if dtype == torch.float64 else 2e-2
    ref, state = _model_pass(torch.device("cpu"), dtype, MODEL_64)
    got, _ = _model_pass(dev(), dtype, MODEL_64, state)
    assert ref.keys() == got.keys()
    for k in ref:
        if ref[k].norm() == 0:
            assert got[k].abs().max() <= 1e-6, k
            continue
        assert_rel(got[k], ref[k], tol, k)


# --------------------------------------------------------------------------- checkpoint codec

def test_checkpoint_from_the_device_loads_on_the_cpu(tmp_path):
    """A checkpoint whose model and Adam state live on the device saves (digest over device
    tensors) and loads on the CPU with every tensor equal."""
    from cmr_cli.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
    from cmr_cli.model import CMRNet, MeshTopology, ModelConfig

    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(1), 1)
    net = CMRNet(ModelConfig(image_size=48, uv_height=8, uv_width=16, num_keypoints=3, tex_upconv=1,
                             tex_channels=8, tex_fc_layers=1, tex_convs=1), topo).to(dev())
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    out = net(torch.rand(2, 3, 48, 48, device=dev()))
    (out.verts.sum() + out.uv_image.sum()).backward()
    opt.step()
    path = tmp_path / "dev.pt"
    save_checkpoint(path, Checkpoint(net.cfg.to_dict(), topo.to_dict(), {}, {}, net.state_dict(),
                                     opt.state_dict(), {"rng": torch.get_rng_state()}))
    ck = load_checkpoint(path)
    for k, v in net.state_dict().items():
        assert ck.model[k].device.type == "cpu" and torch.equal(ck.model[k], v.cpu()), k
    exp = [s["exp_avg"] for s in ck.optimizer["state"].values()]
    stepped = [p for p in net.parameters() if p.grad is not None]
    assert len(exp) == len(stepped) > 0 and all(e.device.type == "cpu" for e in exp)


# --------------------------------------------------------------------------- CLI on both devices

@pytest.fixture(scope="module")
def eval_folder(tmp_path_factory):
    """A small ``cmr synth`` collection (64 px, 6 test images)."""
    from cmr_cli.cli import main

    d = tmp_path_factory.mktemp("cuda_eval") / "col"
    assert main(["synth", str(d), "--n-train", "1", "--n-test", "6", "--image-size", "64", "--seed", "3",
                 "--workers", "1"]) == 0
    return d


def test_evaluate_matches_cpu(eval_folder, tmp_path):
    """``cmr evaluate`` of the shipped model on the same test split: mask IoU within 2e-3
    of the CPU's (hard-silhouette pixels may flip at float32 near-ties), PCK within one
    keypoint (0.025: one may sit on the threshold), the 3D measures within 1%."""
    from cmr_cli.cli import main

    scores = {}
    for d in ("cpu", DEVICE):
        js = tmp_path / f"{d.replace(':', '_')}.json"
        assert main(["evaluate", str(SHIPPED_MODEL), str(eval_folder), "--device", d, "--json", str(js),
                     "--mask-size", "64", "--max-3d", "4"]) == 0
        scores[d] = json.loads(js.read_text())
    flat = {}
    for d, s in scores.items():
        flat[d] = {}
        stack = [("", s)]
        while stack:
            pre, o = stack.pop()
            for k, v in o.items():
                if isinstance(v, dict):
                    stack.append((f"{pre}{k}/", v))
                elif isinstance(v, (int, float)) and not isinstance(v, bool):
                    flat[d][pre + k] = float(v)
    a, b = flat["cpu"], flat[DEVICE]
    assert a.keys() == b.keys()
    grid = [k for k in a if k.startswith("grid/") and ("iou" in k or "pck" in k)]
    shape = [k for k in a if k.startswith("shape3d/")]
    assert grid and shape, f"no IoU / PCK / 3D figures in {sorted(a)[:10]}"
    for k in grid:  # PCK: one keypoint of the ~60 visible may sit on the threshold
        tol = 0.025 if "pck" in k else 2e-3
        assert abs(a[k] - b[k]) <= tol, f"{k}: cpu {a[k]} vs {DEVICE} {b[k]}"
    for k in shape:
        assert abs(a[k] - b[k]) <= 1e-2 * max(abs(a[k]), 1e-3), f"{k}: cpu {a[k]} vs {DEVICE} {b[k]}"


def _glb_mesh(path: Path):
    import trimesh

    scene = trimesh.load(path, force="scene")
    meshes = [g for g in scene.dump() if hasattr(g, "faces")] if hasattr(scene, "dump") else [scene]
    big = max(meshes, key=lambda m: len(m.faces))
    return np.asarray(big.vertices, np.float64), np.asarray(big.faces)


def test_predict_glb_matches_cpu(tmp_path):
    """``cmr predict`` of one image on each device: the prediction's vertices (``.npz``, same
    order) within 5e-3 of the mesh's size, and the GLB meshes equal to 5e-3 of their
    bounding-box diagonal (symmetric nearest-neighbour distance), same triangle count."""
    from scipy.spatial import cKDTree

    from cmr_cli.cli import main
    from cmr_cli.predict import load_prediction

    preds, glbs = {}, {}
    for d in ("cpu", DEVICE):
        tag = d.replace(":", "_")
        for suffix in ("npz", "glb"):
            out = tmp_path / f"{tag}.{suffix}"
            assert main(["predict", str(EXAMPLE), "-o", str(out), "--model", str(SHIPPED_MODEL), "--device", d]) == 0
        preds[d] = load_prediction(tmp_path / f"{tag}.npz")
        glbs[d] = _glb_mesh(tmp_path / f"{tag}.glb")
    va, vb = preds["cpu"].verts, preds[DEVICE].verts
    size = np.ptp(va, axis=0).max()
    assert np.abs(va - vb).max() <= 5e-3 * size, f"predicted vertices differ by {np.abs(va - vb).max():.3g}"
    assert np.abs(preds["cpu"].cam - preds[DEVICE].cam).max() <= 5e-3
    (pa, fa), (pb, fb) = glbs["cpu"], glbs[DEVICE]
    assert len(fa) == len(fb) == len(preds["cpu"].faces)
    diag = np.linalg.norm(np.ptp(pa, axis=0))
    gap = max(cKDTree(pb).query(pa)[0].max(), cKDTree(pa).query(pb)[0].max())
    assert gap <= 5e-3 * diag, f"GLB meshes differ by {gap:.3g} (diagonal {diag:.3g})"
