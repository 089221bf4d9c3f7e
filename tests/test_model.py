"""The CMR network: torchvision-compatible ResNet-18 names, heads, UV mirror symmetry."""

import numpy as np
import pytest
import torch

from cmr_cli.errors import CmrError
from cmr_cli.mesh import sample_uv_texture, symmetric_icosphere
from cmr_cli.model import (CMRNet, MeshTopology, ModelConfig, ResNet18Trunk, load_backbone_weights,
                           mirror_uv_half, trunk_output_size)


def _bn(prefix, c):
    return [(f"{prefix}.weight", (c,)), (f"{prefix}.bias", (c,)), (f"{prefix}.running_mean", (c,)),
            (f"{prefix}.running_var", (c,)), (f"{prefix}.num_batches_tracked", ())]


def torchvision_resnet18_keys():
    """torchvision.models.resnet18().state_dict() keys and shapes, written out by hand."""
    keys = [("conv1.weight", (64, 3, 7, 7))] + _bn("bn1", 64)
    cin = 64
    for layer, c in zip((1, 2, 3, 4), (64, 128, 256, 512)):
        for b in (0, 1):
            p = f"layer{layer}.{b}"
            keys.append((f"{p}.conv1.weight", (c, cin if b == 0 else c, 3, 3)))
            keys += _bn(f"{p}.bn1", c)
            keys.append((f"{p}.conv2.weight", (c, c, 3, 3)))
            keys += _bn(f"{p}.bn2", c)
            if b == 0 and layer > 1:
                keys.append((f"{p}.downsample.0.weight", (c, cin, 1, 1)))
                keys += _bn(f"{p}.downsample.1", c)
        cin = c
    keys += [("fc.weight", (1000, 512)), ("fc.bias", (1000,))]
    return keys


def test_trunk_names_match_torchvision():
    want = {k: s for k, s in torchvision_resnet18_keys() if not k.startswith("fc.")}
    assert len(want) == 120
    got = {k: tuple(v.shape) for k, v in ResNet18Trunk().state_dict().items()}
    assert got == want
    assert trunk_output_size(256) == 8 and trunk_output_size(64) == 2


def _fake_torchvision_file(tmp_path, drop_nbt=False):
    g = torch.Generator().manual_seed(0)
    sd = {k: (torch.randn(s, generator=g) if s else torch.tensor(7)) for k, s in torchvision_resnet18_keys()}
    if drop_nbt:
        sd = {k: v for k, v in sd.items() if not k.endswith("num_batches_tracked")}
    p = tmp_path / "resnet18.pth"
    torch.save(sd, p)
    return p, sd


@pytest.mark.parametrize("drop_nbt", [False, True])
def test_backbone_weights_load(tmp_path, drop_nbt):
    p, sd = _fake_torchvision_file(tmp_path, drop_nbt)
    trunk = ResNet18Trunk()
    rep = load_backbone_weights(trunk, p)
    assert rep.ignored == ("fc.bias", "fc.weight")
    assert rep.loaded == (100 if drop_nbt else 120)
    own = trunk.state_dict()
    assert torch.equal(own["layer3.0.downsample.0.weight"], sd["layer3.0.downsample.0.weight"])
    assert torch.equal(own["bn1.running_var"], sd["bn1.running_var"])


def test_backbone_weights_bad(tmp_path):
    p, sd = _fake_torchvision_file(tmp_path)
    trunk = ResNet18Trunk()
    bad = dict(sd)
    bad.pop("layer2.1.conv2.weight")
    torch.save(bad, tmp_path / "missing.pth")
    with pytest.raises(CmrError, match="missing 'layer2.1.conv2.weight'"):
        load_backbone_weights(trunk, tmp_path / "missing.pth")
    bad = dict(sd, **{"conv1.weight": torch.zeros(64, 3, 3, 3)})
    torch.save(bad, tmp_path / "shape.pth")
    with pytest.raises(CmrError, match="shape"):
        load_backbone_weights(trunk, tmp_path / "shape.pth")
    bad = dict(sd, **{"layer5.0.conv1.weight": torch.zeros(1)})
    torch.save(bad, tmp_path / "extra.pth")
    with pytest.raises(CmrError, match="unexpected key"):
        load_backbone_weights(trunk, tmp_path / "extra.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(CmrError, match="cannot read"):
        load_backbone_weights(trunk, tmp_path / "junk.pth")
    with pytest.raises(CmrError, match="no such"):
        load_backbone_weights(trunk, tmp_path / "nope.pth")


@pytest.fixture(scope="module")
def small_net():
    torch.manual_seed(0)
    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(2), 2)
    cfg = ModelConfig(image_size=64, uv_height=16, uv_width=32, num_keypoints=5, tex_upconv=2,
                      tex_channels=32, tex_fc_layers=1, tex_convs=1)
    return CMRNet(cfg, topo).eval()


def test_forward_shapes_and_heads(small_net):
    net = small_net
    topo = net.mesh
    out = net(torch.rand(3, 3, 64, 64))
    V = topo.num_verts
    assert out.verts.shape == (3, V, 3) and out.delta.shape == (3, V, 3)
    assert out.cam.shape == (3, 7) and out.kp3d.shape == (3, 5, 3)
    assert out.tex_flow.shape == (3, 16, 32, 2) and out.uv_image.shape == (3, 3, 16, 32)
    assert out.tex_flow.abs().max() <= 1
    # Symmetric shape: the right half mirrors the left; independent vertices on x = 0.
    ni, ns = topo.num_indep, topo.num_sym
    v = out.verts
    assert torch.allclose(v[:, ni + ns:], v[:, ni:ni + ns] * torch.tensor([-1.0, 1, 1]))
    assert torch.all(v[:, :ni, 0] == 0)
    # Tiny initial deformation; mean shape from the template.
    assert out.delta.abs().max() < 0.05
    assert torch.allclose(out.mean_verts, torch.from_numpy(topo.verts), atol=1e-6)
    # Camera: positive scale, unit quaternion; uniform keypoint assignment.
    assert torch.all(out.cam[:, 0] > 0)
    assert torch.allclose(out.cam[:, 3:].norm(dim=-1), torch.ones(3))
    assert torch.allclose(out.vert2kp, torch.full((5, V), 1.0 / V))
    assert torch.allclose(out.kp3d, out.verts.mean(1, keepdim=True).expand(3, 5, 3), atol=1e-6)
    out2 = net(torch.rand(2, 3, 64, 64), texture=False)
    assert out2.tex_flow is None and out2.uv_image is None


def test_gradients_reach_everything():
    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(1), 1)
    cfg = ModelConfig(image_size=48, uv_height=8, uv_width=16, num_keypoints=3, tex_upconv=1,
                      tex_channels=8, tex_fc_layers=1, tex_convs=1)
    net = CMRNet(cfg, topo).train()
    out = net(torch.rand(2, 3, 48, 48))
    (out.verts.sum() + out.cam.sum() + out.kp3d.pow(2).sum() + out.uv_image.sum()).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
    assert net.mean_free.grad.abs().sum() > 0 and net.vert2kp_logits.grad.abs().sum() > 0


def test_uv_mirror_texel_map():
    half = torch.arange(2 * 8, dtype=torch.float32).view(1, 1, 2, 8)
    full = mirror_uv_half(half)
    W = 16
    assert torch.equal(full[..., 4:12], half)
    u = (2 * torch.arange(W) + 1.0) / W - 1  # texel centres
    for j in range(W):
        uj = float(u[j])
        um = 1 - uj if uj >= 0 else -1 - uj
        jm = int(torch.argmin((u - um).abs()))
        assert torch.equal(full[..., j], full[..., jm])


@pytest.mark.parametrize("level", [2, 3])
def test_mirrored_texture_identical_on_mirrored_faces(level):
    """Sampling the mirrored UV image at a face's points and at the mirror twin's
    corresponding points gives the same colour (mesh.face_uvs, sample_uv_texture)."""
    mesh = symmetric_icosphere(level)
    g = torch.Generator().manual_seed(1)
    tex = mirror_uv_half(torch.rand(1, 3, 32, 32, generator=g))  # full 32 x 64
    uvs = torch.from_numpy(mesh.face_uvs).float()
    faces = mesh.faces
    twin = mesh.face_mirror
    # Corner permutation: corner k of face f (vertex a) <-> corner of twin with mirror(a).
    perm = np.array([[list(faces[twin[f]]).index(mesh.mirror[a]) for a in faces[f]] for f in range(len(faces))])
    w = torch.rand(50, 3, generator=g)
    w = w / w.sum(1, keepdim=True)  # barycentric samples
    pts = torch.einsum("sk,fkc->fsc", w, uvs)
    uvs_t = uvs[torch.from_numpy(twin)]
    uvs_t = torch.gather(uvs_t, 1, torch.from_numpy(perm)[..., None].expand(-1, -1, 2))
    pts_t = torch.einsum("sk,fkc->fsc", w, uvs_t)
    a = sample_uv_texture(tex, pts.reshape(1, -1, 2))
    b = sample_uv_texture(tex, pts_t.reshape(1, -1, 2))
    assert torch.allclose(a, b, atol=1e-5)
    # Without the mirror the check would fail: a random full texture is not symmetric.
    rnd = torch.rand(1, 3, 32, 64, generator=g)
    assert not torch.allclose(sample_uv_texture(rnd, pts.reshape(1, -1, 2)),
                              sample_uv_texture(rnd, pts_t.reshape(1, -1, 2)), atol=1e-3)


def test_config_and_topology_validation():
    with pytest.raises(CmrError, match="UV size"):
        ModelConfig(uv_height=100, uv_width=256).validate()
    with pytest.raises(CmrError, match="at least 48"):
        ModelConfig(image_size=40).validate()
    m = symmetric_icosphere(1)
    topo = MeshTopology.from_symmetric_mesh(m)
    assert topo.subdivisions == 1 and topo.num_free == m.num_free
    back = MeshTopology.from_dict(topo.to_dict())
    assert np.array_equal(back.faces, topo.faces) and back.num_sym == topo.num_sym
    with pytest.raises(TypeError, match="SymmetricMesh"):
        MeshTopology.from_symmetric_mesh({"verts": m.verts})
    with pytest.raises(CmrError, match="num_indep"):
        MeshTopology(m.verts, m.faces, m.num_indep + 1, m.num_sym, m.face_uvs, m.mirror)


def test_smoothing_operator_known_answers():
    from cmr_cli.model.net import smoothing_operator

    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(2), 2)
    V = topo.num_verts
    S = smoothing_operator(topo.faces, V, 2.0)
    assert S.shape == (V, V) and S.dtype == np.float32
    np.testing.assert_allclose(S, S.T, atol=1e-6)
    np.testing.assert_allclose(S.sum(1), 1.0, atol=1e-5)  # a constant offset passes unchanged
    # (I + lam L) S = I, with L = D - A built here from the edges by a set.
    edges = {tuple(sorted((int(f[i]), int(f[(i + 1) % 3])))) for f in topo.faces for i in range(3)}
    L = np.zeros((V, V))
    for a, b in edges:
        L[a, b] = L[b, a] = -1.0
    L[np.diag_indices(V)] = -L.sum(1)
    np.testing.assert_allclose((np.eye(V) + 2.0 * L) @ S, np.eye(V), atol=1e-4)
    # A needle (one vertex moved) keeps about an eighth of its height at lam 2 (0.13),
    # spread over its neighbours; a smooth, low-frequency field (x itself, nearly an
    # eigenvector of L on a sphere) keeps most of it.
    needle = S[:, 0]
    assert 0.1 < needle[0] < 0.15 and needle.min() >= 0
    x = topo.verts[:, 0].astype(np.float64)
    assert np.dot(S @ x, x) / np.dot(x, x) > 0.5
    assert np.allclose(smoothing_operator(topo.faces, V, 0.0), np.eye(V))


def test_smooth_shape_basis_keeps_symmetry_and_smooths_updates():
    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(2), 2)
    kw = dict(image_size=48, uv_height=8, uv_width=16, num_keypoints=3, tex_upconv=1, tex_channels=8,
              tex_fc_layers=1, tex_convs=1)
    torch.manual_seed(0)
    plain = CMRNet(ModelConfig(**kw), topo)
    torch.manual_seed(0)
    smooth = CMRNet(ModelConfig(**kw, shape_smoothing=4.0), topo)
    assert set(plain.state_dict()) == set(smooth.state_dict())  # the operator is not stored
    with torch.no_grad():  # a large, random deformation head, so the basis has work to do
        plain.shape_predictor.pred_layer.weight.normal_(0.0, 0.1)
    smooth.load_state_dict(plain.state_dict())
    img = torch.rand(2, 3, 48, 48)
    a, b = plain(img, texture=False), smooth(img, texture=False)
    ni, ns = topo.num_indep, topo.num_sym
    v = b.verts
    assert torch.allclose(v[:, ni + ns:], v[:, ni:ni + ns] * torch.tensor([-1.0, 1, 1]))
    assert torch.all(v[:, :ni, 0] == 0)
    # The deformation is the plain one through the operator (mirrored, smoothed, folded back).
    from cmr_cli.model.net import smoothing_operator
    S = torch.from_numpy(smoothing_operator(topo.faces, topo.num_verts, 4.0)).double()
    want = (S @ a.delta.double())[:, :topo.num_free]
    assert torch.allclose(b.delta[:, :topo.num_free].double(), want, atol=1e-5)
    # Smoother: the Laplacian's energy falls by far more than the deformation's size.
    from cmr_cli._mesh_torch import Laplacian
    lap = Laplacian(topo.verts, topo.faces)
    rough = lambda d: (lap(d).norm(dim=-1).mean() / d.norm(dim=-1).mean()).item()  # noqa: E731
    assert rough(b.delta) < 0.5 * rough(a.delta)
    # An optimiser step's change of the mean shape passes through the same operator.
    before = smooth.mean_free.detach().clone()
    with torch.no_grad():
        smooth.mean_free[ni + 3, 1] += 1.0  # a needle's update
        plain.mean_free[ni + 3, 1] += 1.0
    change = torch.zeros_like(before)
    change[ni + 3, 1] = 1.0
    smooth.smooth_mean_update(before)
    assert torch.allclose(smooth.mean_free - before, smooth.smooth_free(change), atol=1e-7)
    assert (smooth.mean_free - before).abs().gt(1e-6).sum() > 10 and (smooth.mean_free - before).max() < 0.3
    p0 = plain.mean_free.detach().clone()
    plain.smooth_mean_update(before)  # no basis: unchanged
    assert torch.equal(plain.mean_free, p0)
    with pytest.raises(CmrError, match="shape smoothing"):
        ModelConfig(**kw, shape_smoothing=-1.0).validate()


def test_latent_dropout_acts_in_training_only():
    """--latent-dropout: with p 0.5 two training-mode forwards differ, and about half the
    latent's entries reach the heads as 0; in eval mode the model predicts exactly as the
    same weights without dropout."""
    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(2), 2)
    kw = dict(image_size=48, uv_height=8, uv_width=16, num_keypoints=3, tex_upconv=1, tex_channels=8,
              tex_fc_layers=1, tex_convs=1)
    torch.manual_seed(0)
    plain = CMRNet(ModelConfig(**kw), topo)
    drop = CMRNet(ModelConfig(**kw, latent_dropout=0.5), topo)
    drop.load_state_dict(plain.state_dict())
    img = torch.rand(4, 3, 48, 48, generator=torch.Generator().manual_seed(1))
    plain.eval(), drop.eval()
    with torch.no_grad():
        a, b = plain(img), drop(img)
    for x, y in ((a.verts, b.verts), (a.cam, b.cam), (a.uv_image, b.uv_image)):
        assert torch.equal(x, y)
    drop.train()
    seen = []
    drop.shape_predictor.register_forward_pre_hook(lambda m, inp: seen.append(inp[0].detach()))
    with torch.no_grad():
        c, d = drop(img), drop(img)
    assert not torch.allclose(c.verts, d.verts)
    zeros = torch.cat(seen).eq(0).float().mean().item()
    assert 0.4 < zeros < 0.6, zeros
    with pytest.raises(CmrError, match="latent dropout"):
        ModelConfig(**kw, latent_dropout=1.0).validate()


def test_kp2d_head_gives_the_evaluating_model_its_camera():
    """ModelConfig.kp2d_head: a (B, K, 2) output; in training the camera is the anchors
    head's; in eval mode it is the hypothesis keypoint_camera picks from the head's top
    kp2d_top, which, for keypoints made by projecting the 3D keypoints through one
    hypothesis, is that hypothesis with its scale and translation."""
    from cmr_cli.camera import project
    from cmr_cli.model.camera_head import keypoint_camera

    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(2), 2)
    kw = dict(image_size=48, uv_height=8, uv_width=16, num_keypoints=6, tex_upconv=1, tex_channels=8,
              tex_fc_layers=1, tex_convs=1, camera_head="anchors", num_anchors=8)
    torch.manual_seed(0)
    net = CMRNet(ModelConfig(**kw, kp2d_head=True, kp2d_top=0), topo)
    with torch.no_grad():
        net.vert2kp_logits.normal_(0, 5)
    img = torch.rand(3, 3, 48, 48, generator=torch.Generator().manual_seed(1))
    net.train()
    tr = net(img, texture=False)
    assert tr.kp2d.shape == (3, 6, 2) and torch.equal(tr.cam, tr.cam_head.cam)
    net.eval()
    with torch.no_grad():
        ev = net(img, texture=False)
        assert torch.allclose(ev.cam, keypoint_camera(ev.cam_head, ev.kp3d, ev.kp2d, 0))
        # Keypoints made by one hypothesis (scale 0.8, a shift): that camera comes back.
        j = torch.tensor([5, 2, 7])
        q = ev.cam_head.hyp_quats[torch.arange(3), j]
        cam = torch.cat([torch.full((3, 1), 0.8), torch.tensor([[0.1, -0.2]]).repeat(3, 1), q], dim=-1)
        got = keypoint_camera(ev.cam_head, ev.kp3d, project(ev.kp3d, cam), 0)
    torch.testing.assert_close(got[:, :3], cam[:, :3], atol=1e-4, rtol=0)
    assert torch.allclose(got[:, 3:].abs(), q.abs(), atol=1e-6)
    plain = CMRNet(ModelConfig(**kw), topo)
    assert plain.kp2d_predictor is None and plain(img, texture=False).kp2d is None
