"""The 3D surface measures (F-score, spike share, extent ratios) on meshes with known answers,
and their place in ``score()`` and the printed tables."""

import numpy as np
import pytest
import trimesh

from cmr_cli.evaluate import (FSCORE_THRESHOLDS, SPIKE_DEG, angle_deficits, axis_extents, bbox_diagonal,
                              extent_ratios, fscore, mesh_chamfer, sample_surface, spike_share)


def _sphere(level=3):
    m = trimesh.creation.icosphere(subdivisions=level, radius=1.0)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _needled(verts, share=0.05, height=0.5, seed=0):
    """``verts`` with ``share`` of them (random, fixed seed) moved radially out by ``height``
    times the radius; also their indices."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(verts), int(round(share * len(verts))), replace=False)
    v = verts.copy()
    v[idx] *= 1 + height
    return v, idx


def _rotation(seed=1):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


# --------------------------------------------------------------------------- F-score

def test_fscore_sphere_against_itself_is_one():
    v, f = _sphere()
    pts = sample_surface(v, f, 5000, seed=0)
    r = fscore(pts, pts, diagonal=bbox_diagonal(v))
    assert r.thresholds.tolist() == list(FSCORE_THRESHOLDS)
    assert r.diagonal == pytest.approx(2 * np.sqrt(3))  # the icosphere's box is [-1, 1]^3
    np.testing.assert_array_equal(r.fscore, [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(r.precision, 1.0)
    np.testing.assert_array_equal(r.recall, 1.0)
    # Two independent samplings of one surface: 1 at distances well above the sample spacing.
    other = sample_surface(v, f, 5000, seed=1)
    r2 = fscore(other, pts, diagonal=bbox_diagonal(v))
    assert r2.fscore[2] == 1.0 and 0.5 < r2.fscore[0] < 1.0


def test_fscore_sphere_against_a_copy_scaled_by_1_2():
    v, f = _sphere()
    pts = sample_surface(v, f, 5000, seed=0)
    D = bbox_diagonal(v)
    # Every sample lies between the smallest face-plane distance r_min and 1 from the centre,
    # so a scaled sample is at least 1.2 r_min - 1 (0.1946) from every true one; and each is
    # at most 0.2 from its own unscaled sample.
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    r_min = np.min(np.abs((n * tri[:, 0]).sum(1)) / np.linalg.norm(n, axis=1))
    gap = 1.2 * r_min - 1
    thresholds = (0.01, 0.02, 0.05, 0.1)
    assert 0.05 * D < gap and 0.1 * D >= 0.2  # 0.173 < 0.195, 0.346 >= 0.2
    r = fscore(1.2 * pts, pts, thresholds, diagonal=D)
    np.testing.assert_array_equal(r.fscore, [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(r.precision, r.fscore)
    # The default thresholds and diagonal (the true points' box) give 0 at 1, 2 and 5 %.
    np.testing.assert_array_equal(fscore(1.2 * pts, pts).fscore, [0.0, 0.0, 0.0])


def test_fscore_known_intermediate_cases():
    # Precision 1, recall 1/2: the prediction is one of two true spheres, far apart.
    v, f = _sphere(2)
    pts = sample_surface(v, f, 2000, seed=0)
    gt = np.concatenate([pts, pts + [10.0, 0, 0]])
    r = fscore(pts, gt)
    np.testing.assert_array_equal(r.precision, 1.0)
    np.testing.assert_array_equal(r.recall, 0.5)
    np.testing.assert_allclose(r.fscore, 2 / 3)
    # Ten true points on a line (unit spacing, diagonal 9) and a prediction that lifts the
    # last five off it by 0.3, 0.3, 0.3, 2, 2: nearest distances 0 x5, 0.3 x3, 2 x2 both
    # ways (the true 8 is 1.04 from the predicted 7), so at 0.09, 0.45 and 2.7 both shares
    # are 0.5, 0.8 and 1.
    g = np.zeros((10, 3))
    g[:, 0] = np.arange(10)
    p = g.copy()
    p[5:, 1] = [0.3, 0.3, 0.3, 2.0, 2.0]
    r = fscore(p, g, (0.01, 0.05, 0.3))
    assert r.diagonal == 9.0
    np.testing.assert_allclose(r.distances, [0.09, 0.45, 2.7])
    np.testing.assert_allclose(r.precision, [0.5, 0.8, 1.0])
    np.testing.assert_allclose(r.recall, [0.5, 0.8, 1.0])
    np.testing.assert_allclose(r.fscore, [0.5, 0.8, 1.0])
    # Unequal shares: F is their harmonic mean.
    r = fscore(p[:5], g, (0.01,))
    assert r.precision[0] == 1.0 and r.recall[0] == 0.5 and r.fscore[0] == pytest.approx(2 / 3)
    # Nothing to match: 0, not NaN.
    assert fscore(np.zeros((0, 3)), g).fscore.tolist() == [0.0, 0.0, 0.0]


# --------------------------------------------------------------------------- spikes

@pytest.mark.parametrize("level", [3, 4])  # 642 and 2,562 vertices
def test_spike_sphere_passes_needled_sphere_fails(level):
    v, f = _sphere(level)
    d = angle_deficits(v, f)
    assert np.isfinite(d).all() and d.sum() == pytest.approx(4 * np.pi)  # Gauss-Bonnet, genus 0
    assert np.degrees(np.abs(d)).max() < 2.0
    assert spike_share(v, f) == 0.0
    vn, idx = _needled(v)
    s = spike_share(vn, f)
    # The needle tips fail (a cone of half-angle far under 66 degrees), and so do the
    # saddles around the needles' bases.
    # (all but a few tips whose neighbours are needles too, 3 of 128 at 2,562 vertices).
    assert np.mean(np.degrees(angle_deficits(vn, f)[idx]) > SPIKE_DEG) > 0.95
    assert s >= len(idx) / len(v) and 0.2 < s < 0.4
    # Shorter needles (10 % of the radius) still fail at the tips.
    vs, idx_s = _needled(v, height=0.1)
    assert spike_share(vs, f) >= 0.95 * len(idx_s) / len(v)
    # The threshold is in degrees: a looser one lets more through.
    assert spike_share(vn, f, threshold_deg=170) < s


def test_spike_is_scale_and_rotation_invariant():
    v, f = _sphere(3)
    vn, _ = _needled(v)
    s = spike_share(vn, f)
    R = _rotation()
    for k in (1e-3, 0.37, 250.0):
        moved = k * vn @ R.T + [3.0, -1.0, 7.0]
        np.testing.assert_allclose(angle_deficits(moved, f), angle_deficits(vn, f), atol=1e-9)
        assert spike_share(moved, f) == s


def test_spike_corners_and_open_boundaries():
    box = trimesh.creation.box()
    d = angle_deficits(box.vertices, box.faces)
    np.testing.assert_allclose(np.degrees(d), 90.0)  # a cube corner: 2 pi - 3 pi / 2
    assert spike_share(box.vertices, box.faces) == 1.0
    # An open mesh: the boundary vertices have no deficit (NaN) and are left out.
    v, f = _sphere(2)
    d = angle_deficits(v, f[1:])
    assert np.isnan(d[f[0]]).all() and np.isfinite(np.delete(d, f[0])).all()
    assert spike_share(v, f[1:]) == 0.0
    # A vertex no face uses is left out too.
    d = angle_deficits(np.concatenate([v, [[5.0, 5, 5]]]), f)
    assert np.isnan(d[-1]) and np.isfinite(d[:-1]).all()
    assert np.isnan(spike_share(v, np.zeros((0, 3), np.int64)))


# --------------------------------------------------------------------------- thickness

def test_decimate_to_the_predicted_vertex_count():
    from cmr_cli.evaluate import decimate

    v, f = _sphere(4)  # 2,562 vertices
    dv, df = decimate(v, f, 642)
    assert len(df) == 2 * 642 - 4
    assert len(dv) == 642  # closed genus 0: V = F / 2 + 2
    m = trimesh.Trimesh(dv, df, process=False)
    assert m.is_watertight and m.euler_number == 2
    # Still the unit sphere, and still smooth at the coarser meshing.
    np.testing.assert_allclose(np.linalg.norm(dv, axis=1), 1.0, atol=0.02)
    assert spike_share(dv, df) == 0.0
    # Needles survive the decimation (it keeps what moves the surface most).
    nv, _ = _needled(v, share=0.02, height=0.5)
    assert spike_share(*decimate(nv, f, 642)) > 0.02
    # A mesh at or below the target is returned as it is.
    v3, f3 = _sphere(3)
    out_v, out_f = decimate(v3, f3, 642)
    np.testing.assert_array_equal(out_f, f3)
    np.testing.assert_array_equal(out_v, v3)


def test_extent_ratios_flat_box():
    unit = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    flat = trimesh.creation.box(extents=(1.0, 1.0, 0.1))
    a = sample_surface(flat.vertices, flat.faces, 20000, seed=0)
    b = sample_surface(unit.vertices, unit.faces, 20000, seed=1)
    # Each end of every axis holds more than the 2 % trim (a face of the flat box in x and
    # y: 0.1 / 2.4 = 4 % of its area), so the trimmed extents are the box's own.
    np.testing.assert_allclose(axis_extents(a), [1.0, 1.0, 0.1], atol=1e-9)
    np.testing.assert_allclose(extent_ratios(a, b), [1.0, 1.0, 0.1], atol=1e-9)
    np.testing.assert_allclose(extent_ratios(a, b, trim=0.0), [1.0, 1.0, 0.1], atol=1e-9)
    np.testing.assert_allclose(extent_ratios(b, b), 1.0)
    # On a sphere the height of a surface sample is uniform (Archimedes): 96 % of 2.
    v, f = _sphere(4)
    np.testing.assert_allclose(axis_extents(sample_surface(v, f, 20000, seed=2)), 1.92, atol=0.01)
    # A flat true extent gives NaN, not inf.
    assert np.isnan(extent_ratios(b, np.zeros((10, 3)))).all()


def test_extent_ignores_a_few_needles():
    v, f = _sphere(3)
    vn, _ = _needled(v, share=0.005)  # three needles
    pts_n = sample_surface(vn, f, 10000, seed=0)
    pts = sample_surface(v, f, 10000, seed=1)
    assert np.all(np.abs(extent_ratios(pts_n, pts) - 1) < 0.03)
    assert np.any(extent_ratios(pts_n, pts, trim=0.0) > 1.1)  # the bounding box is stretched


# --------------------------------------------------------------------------- score() and the tables

def _ellipsoid_case(n_img=2):
    """True meshes: one smooth ellipsoid (radii 1, 2, 0.8) for every image, keypoints 15 of
    its vertices, every camera looking along x (image x = y, image y = z, depth = x);
    predictions: the ellipsoid flattened to 25 % along z (full model) and the ellipsoid
    with needles (mean shape), in the true frame."""
    from cmr_cli.train.evaluation import CAMERAS, SHAPES, GroundTruth, Predictions

    v, f = _sphere(3)
    ell = v * [1.0, 2.0, 0.8]
    kp_idx = np.linspace(0, len(v) - 1, 15).round().astype(int)
    kp = ell[kp_idx]
    flat = ell * [1.0, 1.0, 0.25]
    needled, _ = _needled(ell)
    view = np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]])
    gt = GroundTruth(rot=np.repeat(view[None], n_img, 0), keypoints3d=np.repeat(kp[None], n_img, 0),
                     mean_keypoints3d=kp, verts=np.repeat(ell[None], n_img, 0).astype(np.float32), faces=f)
    cam = np.zeros((n_img, 7))
    cam[:, 0] = 1.0
    cam[:, 3] = 1.0  # identity quaternion
    kp_gt = np.concatenate([np.zeros((n_img, 15, 2)), np.ones((n_img, 15, 1))], axis=2)
    grid = {(s, c): np.full(n_img, 0.5) for s in SHAPES for c in CAMERAS}
    pred = Predictions(index=np.arange(n_img), iou=grid, kp2d={k: np.zeros((n_img, 15, 2)) for k in grid},
                       kp_gt=kp_gt, cam=cam, sfm_cam=cam.copy(), has_sfm=np.zeros(n_img, bool),
                       verts=np.repeat(flat[None], n_img, 0), mean_verts=needled, kp3d=np.repeat(kp[None], n_img, 0),
                       mean_kp3d=kp, faces=f)
    return pred, gt


def test_score_reports_fscore_spike_and_extent(capsys):
    from cmr_cli.commands.evaluate import print_scores
    from cmr_cli.train.evaluation import score

    pred, gt = _ellipsoid_case()
    res = score(pred, gt, chamfer_points=3000, model_shape=gt.mean_keypoints3d)
    s3 = res["shape3d"]
    assert res["frame_alignment"]["residual"] < 1e-9
    keys = {"chamfer", "voxel_iou", "fscore@0.01", "fscore@0.02", "fscore@0.05", "spike", "extent_ratio"}
    for s in ("full", "mean"):
        assert keys <= set(s3[s]), s3[s]
        assert all(0.0 <= s3[s][k] <= 1.0 for k in keys - {"chamfer", "extent_ratio"})
        assert s3[s]["fscore@0.01"] <= s3[s]["fscore@0.02"] <= s3[s]["fscore@0.05"]
        assert len(s3[s]["extent_ratio"]) == 3
    # The Chamfer distance is the one mesh_chamfer gives, on the same samples.
    flat, ell = pred.verts[0], gt.verts[0].astype(np.float64)
    assert s3["full"]["chamfer"] == pytest.approx(np.mean(
        [mesh_chamfer(flat, pred.faces, ell, gt.faces, n=3000, seed=i) for i in range(len(pred.index))]), rel=1e-12)
    # The flattened ellipsoid: smooth, as wide and long as the truth, a quarter as thick.
    assert s3["full"]["spike"] == 0.0
    # (A flat shape's trimmed extents across are a few % short of a round one's: its area
    # thins out towards the rim.)
    np.testing.assert_allclose(s3["full"]["extent_ratio"], [1.0, 1.0, 0.25], atol=0.06)
    np.testing.assert_allclose(s3["full"]["extent_ratio_view"], [1.0, 0.25, 1.0], atol=0.06)
    # The needled one: spiky, and its surface off the truth in places.
    assert s3["mean"]["spike"] > 0.15
    assert s3["mean"]["fscore@0.05"] < 0.99
    # The true mesh: smooth, and a second sampling of itself matches at 5 %.
    assert s3["gt"]["spike"] == 0.0 and s3["gt"]["num_verts"] == 642 and s3["num_verts"] == 642
    assert s3["gt"]["spike_resampled"] == 0.0  # already at the predicted vertex count
    assert s3["gt"]["fscore@0.05"] == 1.0 and 0.0 < s3["gt"]["fscore@0.01"] <= 1.0
    res.update(annotations="a.mat")
    print_scores(res)
    out = capsys.readouterr().out
    assert "F@1%" in out and "F@5%" in out and "spike" in out and "extent z" in out and "true mesh" in out
    assert "0.25" in out and "642 vertices" in out and "depth" in out
    table = [ln for ln in out.splitlines() if ln[:1] in "┃│" and ("extent x" in ln or "true mesh" in ln or "resampled" in ln)]
    assert len(table) == 3  # the header, the true mesh, and the true mesh at the predicted vertex count
    assert any("resampled" in ln for ln in table)
    assert table and all(len(ln) <= 80 for ln in table)
    # A result from before these measures (no "spike") still prints.
    for s in ("full", "mean"):
        res["shape3d"][s] = {k: res["shape3d"][s][k] for k in ("chamfer", "voxel_iou")}
    print_scores(res)
    out = capsys.readouterr().out
    assert "voxel IoU" in out and "F@1%" not in out
