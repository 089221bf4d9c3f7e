"""Checkpoint round trip, atomic writes, and clear errors on bad files."""

import io
import zipfile

import pytest
import torch

from cmr_cli.checkpoint import FORMAT_VERSION, Checkpoint, load_checkpoint, payload_digest, save_checkpoint
from cmr_cli.data import load_category
from cmr_cli.errors import CmrError
from cmr_cli.mesh import symmetric_icosphere
from cmr_cli.model import CMRNet, MeshTopology, ModelConfig


@pytest.fixture(scope="module")
def trained():
    torch.manual_seed(0)
    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(1), 1)
    cfg = ModelConfig(image_size=48, uv_height=8, uv_width=16, num_keypoints=15, tex_upconv=1, tex_channels=8,
                      tex_fc_layers=1, tex_convs=1)
    net = CMRNet(cfg, topo)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    out = net(torch.rand(2, 3, 48, 48))
    (out.verts.pow(2).mean() + out.uv_image.mean()).backward()
    opt.step()
    ck = Checkpoint(model_config=cfg.to_dict(), mesh=topo.to_dict(), category=load_category("cub").to_json(),
                    options={"texture_loss": "l1-ssim", "weights": {"kp": 30.0}, "epochs": 3},
                    model=net.state_dict(), optimizer=opt.state_dict(),
                    train_state={"epoch": 2, "step": 10, "torch_rng": torch.get_rng_state()})
    return net, opt, ck


@pytest.fixture()
def small():
    """A checkpoint of a tiny module (fast) for the error cases."""
    lin = torch.nn.Linear(4, 3)
    opt = torch.optim.Adam(lin.parameters())
    lin(torch.rand(2, 4)).sum().backward()
    opt.step()
    ck = Checkpoint(model_config={"image_size": 48}, mesh={"faces": torch.zeros(2, 3, dtype=torch.long)},
                    category={"name": "bird"}, options={"epochs": 3, "texture_loss": "l1-ssim"},
                    model={"mean_free": torch.rand(5, 3), **lin.state_dict()}, optimizer=opt.state_dict(),
                    train_state={"epoch": 1})
    return None, opt, ck


def test_round_trip(tmp_path, trained):
    net, opt, ck = trained
    p = tmp_path / "latest.pt"
    save_checkpoint(p, ck)
    back = load_checkpoint(p)
    assert back.options == ck.options and back.category == ck.category and back.train_state["epoch"] == 2
    assert torch.equal(back.train_state["torch_rng"], ck.train_state["torch_rng"])
    net2 = CMRNet(ModelConfig.from_dict(back.model_config), MeshTopology.from_dict(back.mesh))
    net2.load_state_dict(back.model)
    for (k, a), (_, b) in zip(net.state_dict().items(), net2.state_dict().items()):
        assert torch.equal(a, b), k
    opt2 = torch.optim.Adam(net2.parameters(), lr=1e-3)
    opt2.load_state_dict(back.optimizer)
    assert opt2.state_dict()["state"][0]["step"] == opt.state_dict()["state"][0]["step"]
    # weights_only loading is what load_checkpoint does; the raw file loads the same way.
    raw = torch.load(p, weights_only=True)
    assert raw["format_version"] == FORMAT_VERSION and raw["digest"] == payload_digest(raw)
    assert not list(tmp_path.glob(".*tmp*"))


def test_truncated_and_junk(tmp_path, small):
    p = tmp_path / "c.pt"
    save_checkpoint(p, small[2])
    data = p.read_bytes()
    (tmp_path / "t.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CmrError, match="truncated or corrupt"):
        load_checkpoint(tmp_path / "t.pt")
    (tmp_path / "j.pt").write_bytes(b"hello")
    with pytest.raises(CmrError):
        load_checkpoint(tmp_path / "j.pt")
    with pytest.raises(CmrError, match="no such"):
        load_checkpoint(tmp_path / "none.pt")
    torch.save({"a": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(CmrError, match="not a cmr checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def _rewrite(src, dst, edit):
    raw = torch.load(src, weights_only=True)
    edit(raw)
    torch.save(raw, dst)


def test_tampered_and_other_version(tmp_path, small):
    p = tmp_path / "c.pt"
    save_checkpoint(p, small[2])

    def bump(r):
        r["model"]["mean_free"] = r["model"]["mean_free"] + 1e-3
    _rewrite(p, tmp_path / "tam.pt", bump)
    with pytest.raises(CmrError, match="digest"):
        load_checkpoint(tmp_path / "tam.pt")

    def opts(r):
        r["options"]["epochs"] = 500
    _rewrite(p, tmp_path / "tam2.pt", opts)
    with pytest.raises(CmrError, match="digest"):
        load_checkpoint(tmp_path / "tam2.pt")

    def ver(r):
        r["format_version"] = 99
    _rewrite(p, tmp_path / "v.pt", ver)
    with pytest.raises(CmrError, match="format version 99"):
        load_checkpoint(tmp_path / "v.pt")


class Evil:
    pass


def test_refuses_pickled_objects(tmp_path):
    torch.save({"format": "cmr-checkpoint", "x": Evil()}, tmp_path / "e.pt")
    with pytest.raises(CmrError, match="not a cmr checkpoint|corrupt"):
        load_checkpoint(tmp_path / "e.pt")


def test_failed_write_keeps_previous(tmp_path, small):
    p = tmp_path / "latest.pt"
    save_checkpoint(p, small[2])
    before = p.read_bytes()
    bad = Checkpoint(**{**small[2].__dict__, "options": {"x": object()}})
    with pytest.raises(TypeError):
        save_checkpoint(p, bad)
    assert p.read_bytes() == before
    assert not list(tmp_path.glob(".*tmp*"))
