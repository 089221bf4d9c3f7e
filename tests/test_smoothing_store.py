"""The smooth shape basis's operators stored in a checkpoint.

A checkpoint of a model with a smooth shape basis stores its operators
(``CMRNet.checkpoint_mesh``), so loading builds none; the loader checks them against the
mesh. Known answers: the operators against the dense ``(I + lam L)^-1`` built independently
(``smoothing_operator``); a checkpoint with them against one without (built at load) on
the same weights; and each way of not matching refused with one line.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmr_cli.checkpoint import Checkpoint, save_checkpoint
from cmr_cli.cli import main
from cmr_cli.data import load_category
from cmr_cli.errors import CmrError
from cmr_cli.mesh import symmetric_icosphere
from cmr_cli.model import CMRNet, MeshTopology, ModelConfig
from cmr_cli.model.load import load_model
from cmr_cli.model.net import check_free_smoothing_operators, free_smoothing_operators, smoothing_operator

KW = dict(image_size=48, uv_height=8, uv_width=16, num_keypoints=15, tex_upconv=1, tex_channels=8,
          tex_fc_layers=1, tex_convs=1)


def topology(level: int = 2) -> MeshTopology:
    return MeshTopology.from_symmetric_mesh(symmetric_icosphere(level), level)


def make_net(lam: float = 2.0, level: int = 2) -> CMRNet:
    torch.manual_seed(0)
    net = CMRNet(ModelConfig(**KW, shape_smoothing=lam), topology(level))
    with torch.no_grad():  # a deformation head large enough that the basis has work to do
        net.shape_predictor.pred_layer.weight.normal_(0, 0.05)
    return net.eval()


def save(net: CMRNet, path, mesh: dict | None = None):
    save_checkpoint(path, Checkpoint(model_config=net.cfg.to_dict(), mesh=net.checkpoint_mesh() if mesh is None else mesh,
                                     category=load_category("cub").to_json(), options={}, model=net.state_dict()))
    return path


def test_free_operators_are_the_dense_inverse_on_mirrored_fields():
    """Mirroring free-vertex fields to all vertices, applying the dense (I + lam L)^-1 and
    keeping the free rows gives the free operators' result: x antisymmetric (zero on the
    plane), y and z symmetric."""
    topo = topology(3)
    ni, nf = topo.num_indep, topo.num_free
    for lam in (0.5, 2.0):
        P = free_smoothing_operators(topo, lam)
        S = smoothing_operator(topo.faces, topo.num_verts, lam).astype(np.float64)
        u = np.random.default_rng(1).standard_normal((nf, 3))
        full = np.concatenate([u, u[ni:] * [-1.0, 1.0, 1.0]])
        full[:ni, 0] = 0.0
        want = (S @ full)[:nf]
        got = np.stack([P[0] @ u[:, 0], P[1] @ u[:, 1], P[1] @ u[:, 2]], axis=1)
        np.testing.assert_allclose(got, want, atol=1e-5)
        assert check_free_smoothing_operators(topo, lam, P) is None
        assert "residual" in check_free_smoothing_operators(topo, lam * 1.25, P)
        bad = P.copy()
        bad[1, 5, 7] += 0.05  # one damaged entry
        assert "residual" in check_free_smoothing_operators(topo, lam, bad)
        assert "shape" in check_free_smoothing_operators(topology(2), lam, P)
        bad[1, 5, 7] = np.nan
        assert "NaN" in check_free_smoothing_operators(topo, lam, bad)


def test_stored_operators_load_and_predict_as_built_ones(tmp_path):
    net = make_net()
    stored = save(net, tmp_path / "stored.pt")
    built = save(net, tmp_path / "built.pt", mesh=net.mesh.to_dict())  # as older checkpoints: none stored
    a, b = load_model(stored, "cpu").net, load_model(built, "cpu").net
    torch.testing.assert_close(a.smoother, b.smoother, atol=1e-6, rtol=0)
    img = torch.rand(3, 3, 48, 48, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        oa, ob = a(img), b(img)
    assert ob.delta.abs().max() > 1e-3  # the basis has something to act on
    for x, y in ((oa.verts, ob.verts), (oa.cam, ob.cam), (oa.kp3d, ob.kp3d), (oa.uv_image, ob.uv_image)):
        torch.testing.assert_close(x, y, atol=1e-6, rtol=0)
    # The operators are in the file, beside the topology, and not among the weights.
    from cmr_cli.checkpoint import load_checkpoint
    ck = load_checkpoint(stored)
    assert ck.mesh["smoothing_lam"] == 2.0 and tuple(ck.mesh["smoothing_operators"].shape) == (
        2, net.mesh.num_free, net.mesh.num_free)
    assert "smoother" not in ck.model
    assert "smoothing_operators" not in make_net(0.0).checkpoint_mesh()


@pytest.mark.parametrize("case, needle", [
    ("another lam", "do not match its mesh"),
    ("another mesh", "not (2, "),
    ("lam field", "are for shape_smoothing 3.0"),
    ("no basis", "without a smooth shape basis"),
])
def test_mismatched_operators_are_refused_with_one_line(tmp_path, capsys, case, needle):
    net = make_net()
    mesh = net.checkpoint_mesh()
    if case == "another lam":
        mesh["smoothing_operators"] = torch.from_numpy(free_smoothing_operators(net.mesh, 3.0))
    elif case == "another mesh":
        mesh["smoothing_operators"] = torch.from_numpy(free_smoothing_operators(topology(1), 2.0))
    elif case == "lam field":
        mesh["smoothing_lam"] = 3.0
    else:
        net = make_net(0.0)
        mesh = dict(net.checkpoint_mesh(), smoothing_operators=torch.from_numpy(free_smoothing_operators(net.mesh, 2.0)),
                    smoothing_lam=2.0)
    path = save(net, tmp_path / "bad.pt", mesh=mesh)
    with pytest.raises(CmrError, match="smoothing operators"):
        load_model(path, "cpu")
    from PIL import Image
    img = tmp_path / "img.png"
    Image.fromarray((np.random.default_rng(0).random((64, 64, 3)) * 255).astype(np.uint8)).save(img)
    out = tmp_path / "out.glb"
    assert main(["predict", str(img), "--model", str(path), "-o", str(out), "--no-refine"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err and needle in err and "bad.pt" in err, err
    assert not out.exists()
