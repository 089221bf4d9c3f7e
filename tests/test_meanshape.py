"""The mean-shape initialisation: icosphere vertices moved onto the keypoint hull."""

from __future__ import annotations

import numpy as np
import pytest

from cmr_cli.errors import CmrError
from cmr_cli.mesh import expand_free, symmetric_icosphere
from cmr_cli.sfm.meanshape import (convex_hull, init_meanshape, load_meanshape, ray_hull_exit,
                                   save_meanshape)
from cmr_cli.sfm.toy import bird_mean_shape


@pytest.fixture(scope="module")
def bird():
    return init_meanshape(bird_mean_shape(), 3)


def test_vertices_on_the_hull_along_their_rays(bird):
    S = bird.kp_shape
    v = bird.verts
    hull = convex_hull(S)
    assert bird.hit.all()  # the origin (centroid) is inside: every ray exits once
    # on the boundary: inside every half-space, on at least one plane
    g = v @ hull.equations[:, :3].T + hull.equations[:, 3]
    assert g.max() < 1e-9 and np.all(np.abs(g).min(axis=1) < 1e-9)
    # moved along the ray: same direction as the sphere vertex
    sph = symmetric_icosphere(3).verts
    np.testing.assert_allclose(v / np.linalg.norm(v, axis=1, keepdims=True), sph, atol=1e-9)


def test_matches_trimesh_furthest_hit(bird):
    """Analytic exit points equal trimesh's furthest ray hit on the release's conv_tri mesh."""
    import trimesh

    from cmr_cli.sfm.geometry import delaunay_faces

    S = bird.kp_shape
    m = trimesh.Trimesh(S, delaunay_faces(S), process=False)  # interior faces too, as released
    dirs = symmetric_icosphere(3).verts[::7]
    loc, ray, _ = m.ray.intersects_location(np.zeros_like(dirs), dirs, multiple_hits=True)
    far = np.zeros(len(dirs))
    np.maximum.at(far, ray, np.linalg.norm(loc, axis=1))
    t, hit = ray_hull_exit(dirs, convex_hull(S).equations)
    assert hit.all()
    np.testing.assert_allclose(t, far, rtol=1e-6)


def test_exact_symmetry_and_free_parameterisation(bird):
    m = bird.mesh
    F = np.array([-1.0, 1.0, 1.0])
    np.testing.assert_array_equal(m.verts[m.mirror] * F, m.verts)
    assert np.all(m.verts[: m.num_indep, 0] == 0.0)
    import torch

    full = expand_free(torch.from_numpy(m.free_verts()), m.num_indep).numpy()
    np.testing.assert_array_equal(full, m.verts)
    # outward faces: positive volume
    assert m.to_trimesh().volume > 0


def test_origin_outside_the_hull_keeps_missed_vertices():
    S = bird_mean_shape() + np.array([0.0, 0.0, 1.5])  # the whole shape above the origin
    ms = init_meanshape(S, 2)
    sph = symmetric_icosphere(2).verts
    assert 0 < ms.hit.sum() < len(sph)
    np.testing.assert_array_equal(ms.verts[~ms.hit], sph[~ms.hit])
    # hits are at the far side of the hull: outside points not allowed, at least as far as entry
    hull = convex_hull(S)
    g = ms.verts[ms.hit] @ hull.equations[:, :3].T + hull.equations[:, 3]
    assert g.max() < 1e-9
    assert np.all(ms.verts[ms.hit, 2] > 0)


def test_save_load_roundtrip(bird, tmp_path):
    p = tmp_path / "m.npz"
    save_meanshape(p, bird)
    back = load_meanshape(p)
    np.testing.assert_array_equal(back.verts, bird.verts)
    np.testing.assert_array_equal(back.faces, bird.faces)
    np.testing.assert_array_equal(back.mesh.face_uvs, bird.mesh.face_uvs)
    np.testing.assert_array_equal(back.kp_shape, bird.kp_shape)
    assert back.mesh.num_indep == 32 and back.mesh.num_sym == 305 and back.subdivisions == 3
    z = np.load(p)
    assert z["verts"].dtype == np.float64 and z["faces"].dtype == np.int64


def test_load_errors(bird, tmp_path):
    with pytest.raises(CmrError, match="no such"):
        load_meanshape(tmp_path / "none.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip at all")
    with pytest.raises(CmrError, match="corrupt"):
        load_meanshape(bad)
    p = tmp_path / "m.npz"
    save_meanshape(p, bird)
    z = dict(np.load(p))
    del z["mirror"]
    np.savez(tmp_path / "missing.npz", **z)
    with pytest.raises(CmrError, match="missing mirror"):
        load_meanshape(tmp_path / "missing.npz")
    z = dict(np.load(p))
    z["verts"] = z["verts"].copy()
    z["verts"][40, 0] += 0.1
    np.savez(tmp_path / "asym.npz", **z)
    with pytest.raises(CmrError, match="not symmetric"):
        load_meanshape(tmp_path / "asym.npz")
    z = dict(np.load(p))
    z["faces"] = z["faces"] + 1000
    np.savez(tmp_path / "faces.npz", **z)
    with pytest.raises(CmrError, match="outside"):
        load_meanshape(tmp_path / "faces.npz")


def test_flat_shape_is_an_error():
    S = bird_mean_shape()
    S[:, 2] = 0.0
    with pytest.raises(CmrError, match="flat"):
        init_meanshape(S)
