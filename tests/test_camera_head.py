"""Camera heads (cmr_cli.model.camera_head): representations, losses, anchors."""

import math

import pytest
import torch

from cmr_cli.camera import flip_camera, quat_canonical, quat_flip, quat_to_rotmat, random_rotations, rotmat_to_quat
from cmr_cli.model.camera_head import (CAMERA_HEADS, CameraHead, camera_head_loss, fit_anchors, quat_angle,
                                       rot6d_flip, rot6d_to_rotmat, rotmat_to_rot6d)

D = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))


def test_rot6d_round_trip_and_orthonormal():
    R = random_rotations(200, torch.Generator().manual_seed(0))
    assert torch.allclose(rot6d_to_rotmat(rotmat_to_rot6d(R)), R, atol=1e-12)
    x = torch.randn(50, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    M = rot6d_to_rotmat(x)
    assert torch.allclose(M.transpose(-1, -2) @ M, torch.eye(3, dtype=torch.float64).expand(50, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(M), torch.ones(50, dtype=torch.float64), atol=1e-12)


def test_rot6d_flip_is_mirror_conjugation():
    x = torch.randn(30, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    assert torch.allclose(rot6d_to_rotmat(rot6d_flip(x)), D @ rot6d_to_rotmat(x) @ D, atol=1e-12)
    # and agrees with the quaternion flip the dataset's mirrored crops use
    q = rotmat_to_quat(rot6d_to_rotmat(x))
    assert torch.allclose(quat_to_rotmat(quat_flip(q)), rot6d_to_rotmat(rot6d_flip(x)), atol=1e-10)


def test_quat_angle_known_values_zero_and_finite_gradient():
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    for deg in (0.0, 10.0, 90.0, 179.0):
        a = math.radians(deg)
        q = torch.cat([torch.tensor([math.cos(a / 2)], dtype=torch.float64), axis * math.sin(a / 2)])
        ident = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)
        assert float(quat_angle(q, ident)) == pytest.approx(a, abs=2e-3)
        assert float(quat_angle(-q, ident)) == pytest.approx(a, abs=2e-3)  # sign free
    q = quat_canonical(torch.randn(8, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(3)))
    assert torch.all(quat_angle(q, q) == 0)
    near = (q + 1e-6 * torch.randn_like(q)).requires_grad_(True)
    quat_angle(near, q).sum().backward()
    assert torch.isfinite(near.grad).all()


@pytest.mark.parametrize("kind", CAMERA_HEADS)
def test_head_loss_zero_at_truth_with_finite_gradient(kind):
    torch.manual_seed(0)
    head = CameraHead(16, kind, num_anchors=8).double()
    if kind == "anchors":
        head.set_anchors(fit_anchors(rotmat_to_quat(random_rotations(64, torch.Generator().manual_seed(4))), 8))
    feat = torch.randn(5, 16, dtype=torch.float64)
    out = head(feat)
    # the camera the head predicts is the truth: rotation / st parts vanish
    loss = camera_head_loss(out, out.cam.detach())
    assert float(loss.st.detach()) == 0.0
    if kind != "anchors":  # anchors: the nearest anchor's hypothesis may differ from the argmax one
        assert float(loss.rot.detach()) == pytest.approx(0.0, abs=1e-12)
    loss.total.backward()
    assert all(torch.isfinite(p.grad).all() for p in head.parameters() if p.grad is not None)


def test_anchor_head_at_truth_when_hypothesis_is_exact():
    head = CameraHead(4, "anchors", num_anchors=4).double()
    A = fit_anchors(rotmat_to_quat(random_rotations(40, torch.Generator().manual_seed(5))), 4)
    head.set_anchors(A)
    with torch.no_grad():  # zero residuals; anchor 2 scores highest
        head.residual.weight.zero_(); head.residual.bias.zero_()
        head.logits.weight.zero_(); head.logits.bias.copy_(torch.tensor([0.0, 0.0, 5.0, 0.0]))
    out = head(torch.randn(3, 4, dtype=torch.float64))
    assert torch.allclose(quat_canonical(out.cam[:, 3:]), A.quats[2].double().expand(3, 4), atol=1e-7)
    loss = camera_head_loss(out, out.cam.detach())
    assert float(loss.rot.detach()) == pytest.approx(0.0, abs=1e-6)


def test_fit_anchors_finds_known_clusters_and_mirror_pairs():
    # three tight clusters of rotations (and their mirror images): 6 anchors recover them
    g = torch.Generator().manual_seed(6)
    centres = rotmat_to_quat(random_rotations(3, g))
    noise = torch.randn(3, 50, 4, dtype=torch.float64, generator=g) * 0.01
    data = quat_canonical(centres[:, None, :] + noise).reshape(-1, 4)
    A = fit_anchors(data, 6, seed=0)
    truth = torch.cat([centres, quat_canonical(quat_flip(centres))])
    ang = 2 * torch.acos((A.quats.double() @ truth.T).abs().clamp(max=1))
    assert float(ang.min(dim=1).values.max()) < math.radians(3.0)  # every anchor on a true centre
    assert float(ang.min(dim=0).values.max()) < math.radians(3.0)  # every centre has an anchor
    # mirror pairs
    fq = A.quats[A.flip_index]
    assert torch.allclose(quat_to_rotmat(fq.double()), D @ quat_to_rotmat(A.quats.double()) @ D, atol=1e-6)
    assert torch.equal(A.flip_index[A.flip_index], torch.arange(6))
    # deterministic
    B = fit_anchors(data, 6, seed=0)
    assert torch.equal(A.quats, B.quats)


def test_fit_anchors_rejects_odd_or_empty():
    with pytest.raises(ValueError):
        fit_anchors(torch.randn(10, 4), 5)
    with pytest.raises(ValueError):
        fit_anchors(torch.zeros(0, 4), 4)


def test_anchor_soft_target_prefers_nearest_anchor():
    # logits that put the mass on the anchor nearest the truth give a lower loss than on a far one
    head = CameraHead(2, "anchors", num_anchors=4).double()
    qs = rotmat_to_quat(random_rotations(4, torch.Generator().manual_seed(7)))
    head.set_anchors(fit_anchors(qs, 4))
    gt = torch.cat([torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64), head.anchor_quats[1:2]], dim=1)
    far = int((2 * torch.acos((head.anchor_quats @ head.anchor_quats[1]).abs().clamp(max=1))).argmax())
    losses = []
    for k in (1, far):
        with torch.no_grad():
            head.logits.weight.zero_(); head.logits.bias.zero_(); head.logits.bias[k] = 8.0
        out = head(torch.zeros(1, 2, dtype=torch.float64))
        losses.append(float(camera_head_loss(out, gt).cls.detach()))
    assert losses[0] < losses[1]


def test_flip_camera_matches_quat_flip_for_every_head_output():
    head = CameraHead(8, "6d").double()
    out = head(torch.randn(4, 8, dtype=torch.float64))
    f = flip_camera(out.cam)
    assert torch.allclose(quat_to_rotmat(f[:, 3:]), D @ quat_to_rotmat(out.cam[:, 3:]) @ D, atol=1e-10)


def test_a_wider_anchor_target_is_the_gaussian_of_a_wider_sigma():
    """``target_width`` w: the soft target is softmax(-(angle / (w sigma))^2 / 2); scores equal
    to its log make the classification term 0 at that width only."""
    torch.manual_seed(0)
    anchors = fit_anchors(rotmat_to_quat(random_rotations(300)), 8, seed=0)
    q_gt = rotmat_to_quat(random_rotations(4)).float()
    hyp = anchors.quats[None].expand(4, 8, 4)
    ang = 2.0 * torch.acos((q_gt @ anchors.quats.T).abs().clamp(max=1.0))
    sigma = torch.tensor(anchors.sigma)
    for w in (1.0, 2.5):
        logits = -(ang / (sigma * w)) ** 2 / 2.0
        from cmr_cli.model.camera_head import CameraHeadOutput

        out = CameraHeadOutput("anchors", torch.cat([torch.ones(4, 3), q_gt], -1), None, logits, hyp,
                               anchors.quats, sigma)
        gt = torch.cat([torch.ones(4, 3), q_gt], -1)
        assert float(camera_head_loss(out, gt, target_width=w).cls) == pytest.approx(0.0, abs=1e-6)
        other = 1.0 if w != 1.0 else 2.5
        assert float(camera_head_loss(out, gt, target_width=other).cls) > 1e-3
