"""Evaluation metrics on hand-made masks, keypoints, rotations and meshes."""

import numpy as np
import pytest
import torch
import trimesh

from cmr_cli.camera import euler_to_rotmat
from cmr_cli.evaluate import (IOU_THRESHOLDS, apply_similarity, chamfer_distance, fit_similarity, iou_curve,
                              mask_iou, mesh_chamfer, pck, rotation_errors, summarise_masks, voxel_grid,
                              voxel_iou, voxelize)


def test_mask_iou_known():
    gt = np.zeros((3, 4, 4))
    pred = np.zeros((3, 4, 4))
    gt[0, :2] = 1
    pred[0, 1:3] = 1          # 4 shared of 12 -> 1/3
    gt[1] = 1
    pred[1] = 0.5             # soft: 8 / (16 + 8 - 8) = 0.5
    # image 2: both empty -> 1
    np.testing.assert_allclose(mask_iou(gt, pred), [1 / 3, 0.5, 1.0])
    np.testing.assert_allclose(mask_iou(torch.from_numpy(gt), torch.from_numpy(gt)), 1.0)
    s = summarise_masks([1 / 3, 0.5, 1.0])
    assert s.mean_iou == pytest.approx((1 / 3 + 0.5 + 1) / 3)


def test_iou_curve():
    t, frac = iou_curve(np.array([0.0, 0.5, 1.0, 0.8]))
    assert len(t) == 50 and np.allclose(t, IOU_THRESHOLDS)
    assert frac[0] == 1.0 and frac[-1] == 0.25
    i = np.searchsorted(t, 0.6)
    assert frac[i] == 0.5  # 0.8 and 1.0 are >= 0.61
    assert np.all(np.diff(frac) <= 0)


def test_pck_known():
    # 3 instances, 2 keypoints; normalised errors 0.1 -> 0.055, 0.2 -> 0.11, 0.3 -> 0.165.
    gt = np.zeros((3, 2, 3))
    gt[..., 2] = 1
    pred = np.zeros((3, 2, 2))
    pred[0, 0, 0] = 0.1
    pred[1, 0, 0] = 0.2
    pred[2, 0, 1] = 0.3
    pred[:, 1, 0] = 0.25       # keypoint 1: 0.1375 everywhere
    gt[2, 1, 2] = 0            # ...and invisible in instance 2
    r = pck(pred, gt)
    np.testing.assert_allclose(r.per_keypoint[0], [1 / 3, 0.0])
    np.testing.assert_allclose(r.per_keypoint[1], [2 / 3, 1.0])
    np.testing.assert_allclose(r.mean, [1 / 6, 5 / 6])
    # A keypoint never visible is left out of the mean.
    gt[:, 1, 2] = 0
    r = pck(pred, gt)
    assert np.isnan(r.per_keypoint[0, 1]) and r.mean[0] == pytest.approx(1 / 3)


def test_rotation_errors():
    a = euler_to_rotmat(torch.tensor([0.0, 0.3]), torch.tensor([0.0, 0.0]), torch.tensor([0.0, 0.0]))
    b = euler_to_rotmat(torch.tensor([np.pi / 2, 0.3]), torch.tensor([0.0, 0.0]), torch.tensor([0.0, 0.5]))
    np.testing.assert_allclose(rotation_errors(a, b), [90.0, np.degrees(0.5)], atol=1e-4)


def test_similarity_alignment_recovers_transform():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(10, 3))
    R = euler_to_rotmat(torch.tensor(0.4), torch.tensor(-0.2), torch.tensor(1.1)).double().numpy()
    Y = 2.5 * X @ R.T + np.array([1.0, -2.0, 0.5])
    sim = fit_similarity(X, Y)
    assert sim.scale == pytest.approx(2.5) and np.allclose(sim.R, R) and np.allclose(apply_similarity(sim, X), Y)
    # Weights: zero-weight outliers do not move the fit.
    Y2 = Y.copy()
    Y2[0] += 100
    w = np.ones(10)
    w[0] = 0
    assert np.allclose(apply_similarity(fit_similarity(X, Y2, w), X[1:]), Y[1:])
    # Degenerate source (one point repeated): centroid shift only.
    d = fit_similarity(np.ones((5, 3)), Y[:5])
    assert d.scale == 1.0 and np.allclose(d.R, np.eye(3)) and np.allclose(d.t, Y[:5].mean(0) - 1)


def test_chamfer_known():
    assert chamfer_distance([[0, 0, 0]], [[1, 0, 0]]) == pytest.approx(2.0)
    assert chamfer_distance([[0, 0, 0], [1, 0, 0]], [[0, 0, 0]]) == pytest.approx(0.5)
    box = trimesh.creation.box()
    assert mesh_chamfer(box.vertices, box.faces, box.vertices, box.faces, n=4000) < 0.05
    far = mesh_chamfer(box.vertices, box.faces, box.vertices + [3, 0, 0], box.faces, n=2000)
    assert far == pytest.approx(5.0, rel=0.02)  # each surface point is 2.5 on average from the other box


def _cube(lo, hi):
    m = trimesh.creation.box(bounds=[lo, hi])
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_voxel_iou_cubes_and_sphere():
    va, fa = _cube([0, 0, 0], [1, 1, 1])
    vb, fb = _cube([0.5, 0, 0], [1.5, 1, 1])
    # Grid over the union, side 1.5 * 1.02 / 32; true IoU 1/3, voxel IoU within a voxel row.
    iou = voxel_iou(va, fa, vb, fb, res=32)
    assert iou == pytest.approx(1 / 3, abs=0.03)
    assert voxel_iou(va, fa, va, fa) == 1.0
    vc, fc = _cube([2, 2, 2], [3, 3, 3])
    assert voxel_iou(va, fa, vc, fc) == 0.0
    # Occupied volume of a unit cube in a grid of known spacing.
    origin, spacing = np.array([-0.25, -0.25, -0.25]), 1.5 / 32
    occ = voxelize(va, fa, origin, spacing, 32)
    centres = origin[0] + (np.arange(32) + 0.5) * spacing
    n = int(((centres >= 0) & (centres <= 1)).sum())
    assert occ.sum() == n ** 3
    # A sphere fills pi/6 of its bounding cube.
    s = trimesh.creation.icosphere(subdivisions=4)
    o, sp = voxel_grid(s.vertices, res=32, pad=0.0)
    frac = voxelize(s.vertices, s.faces, o, sp, 32).mean()
    assert frac == pytest.approx(np.pi / 6, abs=0.02)


def test_alignment_then_shape_measures_are_perfect():
    s = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(s.vertices) * [1.0, 0.6, 0.4]
    R = euler_to_rotmat(torch.tensor(0.7), torch.tensor(0.3), torch.tensor(-0.4)).double().numpy()
    moved = 0.5 * v @ R.T + [0.2, 0.1, -0.3]
    kp_idx = [0, 5, 17, 40, 77, 100]
    sim = fit_similarity(moved[kp_idx], v[kp_idx])
    aligned = apply_similarity(sim, moved)
    assert np.allclose(aligned, v, atol=1e-6)
    assert voxel_iou(aligned, s.faces, v, s.faces) == 1.0


def test_voxelize_overlapping_parts_as_union():
    va, fa = _cube([0, 0, 0], [1, 1, 1])
    vb, fb = _cube([0.5, 0, 0], [1.5, 1, 1])
    v = np.concatenate([va, vb])
    f = np.concatenate([fa, fb + len(va)])
    o, sp = voxel_grid(v, res=32)
    union = voxelize(va, fa, o, sp) | voxelize(vb, fb, o, sp)
    assert np.array_equal(voxelize(v, f, o, sp), union)
    parity = voxelize(v, f, o, sp, components=False)  # the overlap cancels out
    assert parity.sum() < union.sum()
