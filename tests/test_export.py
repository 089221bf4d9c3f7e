"""Export library: frame, atlas rasteriser and baking, OBJ / PLY writers, atomic writes.

Test data: the symmetric icosphere (level 3), deformed, with synthetic spherical UV
images: a smooth image periodic in ``u`` (quantitative checks) and a gradient with a
checker (mistakes show).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from cmr_cli.errors import CmrError
from cmr_cli.export import (CANONICAL_TO_GLTF, TexturedMesh, bake_atlas, bake_texture, canonical_to_gltf,
                            compute_atlas, export_mesh, gltf_to_canonical, output_files, rasterize_atlas,
                            sample_image_bilinear, sample_spherical_image, uv_image_to_hwc)
from cmr_cli.mesh import sample_uv_texture, sphere_uv, symmetric_icosphere

HUV, WUV = 128, 256


def deformed_verts(level: int = 3) -> np.ndarray:
    """A bird-ish symmetric blob: stretched along Y, squashed in Z, with a bent back."""
    v = symmetric_icosphere(level).verts.copy()
    v[:, 1] *= 1.5
    v[:, 2] *= 0.8
    v[:, 1] -= 0.25 * v[:, 2] ** 2
    v *= 1.0 + 0.08 * np.sin(3 * v[:, :1]) * np.cos(2 * v[:, 1:2])
    return v


def smooth_image(periods: int = 3) -> np.ndarray:
    """(3, H, W) in [0.15, 0.85], a smooth function on the sphere: sinusoids with whole
    periods across the width (continuous across the u seam) that fade out towards the
    top and bottom rows (continuous at the poles), and a ramp down the height."""
    y, x = np.mgrid[:HUV, :WUV].astype(np.float64)
    px = 2 * np.pi * (x + 0.5) / WUV
    fade = np.sin(np.pi * (y + 0.5) / HUV)
    r = 0.5 + 0.35 * np.sin(periods * px) * fade
    g = 0.5 + 0.35 * np.cos(2 * px) * fade ** 2
    b = 0.15 + 0.7 * (y + 0.5) / HUV
    return np.stack([r, g, b]).astype(np.float32)


def checker_image() -> np.ndarray:
    """(3, H, W): a colour gradient with a 16-texel checker, never black."""
    y, x = np.mgrid[:HUV, :WUV].astype(np.float64)
    chk = ((x // 16 + y // 16) % 2)
    return np.stack([0.2 + 0.6 * chk, 0.1 + 0.8 * x / WUV, 0.1 + 0.8 * y / HUV]).astype(np.float32)


@pytest.fixture(scope="module")
def sm():
    return symmetric_icosphere(3)


@pytest.fixture(scope="module")
def baked(sm):
    """(verts, atlas, TexturedMesh) at a 512 atlas with the smooth image."""
    v = deformed_verts()
    atlas = compute_atlas(v, sm.faces, 512)
    tm = bake_atlas(v, sm.faces, sm.face_uvs, smooth_image(), 512, atlas=atlas,
                    keypoints=v[[0, 5, 40]], keypoint_names=["Beak", "Tail", "Back"])
    return v, atlas, tm


def surface_samples(faces_idx: np.ndarray, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    f = np.repeat(faces_idx, n)
    b = rng.dirichlet([1.0, 1.0, 1.0], size=len(f))
    return f, b


# --------------------------------------------------------------------------- frame

def test_frame_is_a_proper_rotation_with_head_front_and_back_up():
    R = CANONICAL_TO_GLTF
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    # Rows are the glTF axes in canonical coordinates: X = Y x Z (right-handed).
    assert np.allclose(np.cross(R[1], R[2]), R[0])
    head = np.array([0.0, -1.0, 0.0])     # canonical: the head is at -Y (crown -> tail is +Y)
    dorsal = np.array([0.0, 0.0, 1.0])    # canonical +Z: the bird's back, up
    tail = np.array([0.0, 1.0, 0.0])
    left = np.array([1.0, 0.0, 0.0])      # object's left
    assert np.allclose(canonical_to_gltf(head), [0, 0, 1])     # faces the viewer (+Z)
    assert np.allclose(canonical_to_gltf(dorsal), [0, 1, 0])   # upright (+Y up)
    assert np.allclose(canonical_to_gltf(tail), [0, 0, -1])
    assert np.allclose(canonical_to_gltf(left), [1, 0, 0])     # on the viewer's right
    p = np.random.default_rng(0).normal(size=(5, 4, 3))
    assert np.allclose(gltf_to_canonical(canonical_to_gltf(p)), p)
    with pytest.raises(ValueError):
        canonical_to_gltf(np.zeros((3, 2)))


# --------------------------------------------------------------------------- atlas

def test_compute_atlas_keeps_faces_and_fits_the_unit_square(sm, baked):
    v, atlas, tm = baked
    assert np.array_equal(atlas.vmapping[atlas.faces], sm.faces)
    assert atlas.uv.min() >= 0 and atlas.uv.max() <= 1
    assert len(atlas.vmapping) >= sm.num_verts and atlas.chart_count >= 1
    assert np.array_equal(tm.source_index, atlas.vmapping)
    assert np.allclose(tm.verts, v[atlas.vmapping])
    # Charts do not overlap: every texel centre lies inside at most one triangle.
    pix, fid, bary, inside = rasterize_atlas(atlas.uv, atlas.faces, 512, gutter=0.0)
    assert len(np.unique(pix)) == len(pix) and inside.all()
    # Texel-area / UV-area sanity: rasterised texels match the triangles' total area.
    P = atlas.uv[atlas.faces] * 512
    d1, d2 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
    area = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]).sum()
    assert abs(len(pix) - area) / area < 0.01


def test_rasterize_atlas_matches_brute_force():
    """Every texel against every triangle, by brute force, on a small atlas."""
    sm2 = symmetric_icosphere(2)
    atlas = compute_atlas(deformed_verts(2), sm2.faces, 48, padding=2)
    S, g = 48, 1.5
    pix, fid, bary, inside = rasterize_atlas(atlas.uv, atlas.faces, S, gutter=g)
    assert np.allclose(bary.sum(axis=1), 1.0)
    P = atlas.uv[atlas.faces] * S  # (F, 3, 2)
    yy, xx = np.mgrid[:S, :S]
    c = np.stack([xx.ravel() + 0.5, yy.ravel() + 0.5], axis=1)  # (T, 2)
    e1, e2 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    d = c[:, None, :] - P[None, :, 0]  # (T, F, 2)
    b1 = (d[..., 0] * e2[:, 1] - d[..., 1] * e2[:, 0]) / det
    b2 = (d[..., 1] * e1[:, 0] - d[..., 0] * e1[:, 1]) / det
    B = np.stack([1 - b1 - b2, b1, b2], axis=-1)  # (T, F, 3)
    elen = np.stack([np.linalg.norm(P[:, 2] - P[:, 1], axis=1), np.linalg.norm(P[:, 2] - P[:, 0], axis=1),
                     np.linalg.norm(P[:, 1] - P[:, 0], axis=1)], axis=1)
    dist = B * (np.abs(det)[:, None] / elen)[None]  # (T, F, 3) signed texels to each edge
    score = dist.min(axis=-1)  # (T, F)
    # Only chart-border edges (no twin edge in the atlas) grow by the gutter.
    f = atlas.faces
    opp = [(1, 2), (2, 0), (0, 1)]
    edges = {(a, b) for t in f.tolist() for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    border = np.array([[(t[j], t[i]) not in edges for i, j in opp] for t in f.tolist()])  # (F, 3)
    lenient = (dist >= np.where(border, -g - 1e-9, -1e-9)[None]).all(axis=-1)  # ties on the
    strict = (dist >= np.where(border, -g + 1e-9, 1e-9)[None]).all(axis=-1)    # gutter's edge
    score = np.where(lenient, score, -np.inf)
    # The gutter is also bounded by each triangle's bounding box grown by g (it cuts
    # the spikes that moving the edges outwards makes at sharp corners).
    lo, hi = P.min(axis=1) - g, P.max(axis=1) + g
    in_box = ((c[:, None] >= lo[None]) & (c[:, None] <= hi[None])).all(axis=-1)
    score = np.where(in_box, score, -np.inf)
    must = (strict & in_box).any(axis=1)
    best = score.max(axis=1)
    expect_inside = best >= 0
    expect_any = best > -np.inf
    got = np.zeros(S * S, bool)
    got[pix] = True
    assert len(np.unique(pix)) == len(pix)
    # Tolerate texel centres within 1e-9 of an edge either way.
    sure_in = best > 1e-9
    assert got[must].all() and not got[~expect_any].any()
    got_inside = np.zeros(S * S, bool)
    got_inside[pix[inside]] = True
    assert got_inside[sure_in].all() and not got_inside[best < -1e-9].any()
    # Each assigned texel's triangle is (one of) the nearest, with its barycentrics.
    assert np.allclose(score[pix, fid], best[pix], atol=1e-9)
    assert np.allclose(bary, B[pix, fid], atol=1e-9)
    assert expect_inside.sum() > 0.3 * S * S


def test_sample_spherical_image_matches_the_models_lookup():
    import torch

    img = checker_image()
    rng = np.random.default_rng(1)
    uv = np.stack([rng.uniform(-1.3, 1.3, 2000), rng.uniform(-1.1, 1.1, 2000)], axis=1)
    ours = sample_spherical_image(uv_image_to_hwc(img), uv)
    ref = sample_uv_texture(torch.from_numpy(img)[None], torch.from_numpy(uv).float()[None])[0].T.numpy()
    assert np.abs(ours - ref).max() < 1e-4


def test_uv_image_layouts_agree():
    import torch

    img = checker_image()
    a = uv_image_to_hwc(img)
    assert a.shape == (HUV, WUV, 3) and a.dtype == np.float32
    assert np.array_equal(uv_image_to_hwc(img.transpose(1, 2, 0)), a)
    assert np.array_equal(uv_image_to_hwc(torch.from_numpy(img)), a)
    assert np.abs(uv_image_to_hwc(np.rint(img.transpose(1, 2, 0) * 255).astype(np.uint8)) - a).max() <= 0.5 / 255 + 1e-6
    with pytest.raises(ValueError):
        uv_image_to_hwc(np.zeros((4, 8, 8)))
    with pytest.raises(ValueError):
        uv_image_to_hwc(np.full((3, 8, 8), np.nan))


def _atlas_vs_sphere(tm, sm, image, faces_idx, n=40, seed=0):
    """Max/mean abs colour difference (in [0, 1]) between the baked atlas and the
    spherical image at random surface points of ``faces_idx``."""
    f, b = surface_samples(faces_idx, n, seed)
    auv = np.einsum("nk,nkc->nc", b, tm.uv[tm.faces[f]])
    suv = np.einsum("nk,nkc->nc", b, sm.face_uvs[f])
    from_atlas = sample_image_bilinear(tm.texture, auv) / 255.0
    from_sphere = sample_spherical_image(uv_image_to_hwc(image), suv)
    err = np.abs(from_atlas - from_sphere)
    return err.max(), err.mean(), suv


def test_baked_atlas_reproduces_the_spherical_texture(sm, baked):
    v, atlas, tm = baked
    assert tm.texture.shape == (512, 512, 3) and tm.texture.dtype == np.uint8
    img = smooth_image()
    mx, mean, _ = _atlas_vs_sphere(tm, sm, img, np.arange(sm.num_faces))
    assert mx < 0.03 and mean < 0.004, (mx, mean)
    # Faces crossing the u seam (their u runs past 1) are reproduced as well ...
    seam = np.flatnonzero(sm.face_uvs[:, :, 0].max(axis=1) > 1.0)
    assert len(seam) >= 8
    mx_s, mean_s, suv = _atlas_vs_sphere(tm, sm, img, seam, n=200, seed=1)
    assert mx_s < 0.03 and mean_s < 0.004, (mx_s, mean_s)
    # ... and the check would see a seam bug: clamping u instead of wrapping it is far off.
    assert (suv[:, 0] > 1).mean() > 0.2
    f, b = surface_samples(seam, 200, 1)
    clamped = suv.copy()
    clamped[:, 0] = np.clip(clamped[:, 0], -1, 1)
    wrong = sample_spherical_image(uv_image_to_hwc(img), clamped)
    right = sample_spherical_image(uv_image_to_hwc(img), suv)
    assert np.abs(wrong - right).max() > 0.1


def test_bake_at_1024_with_checker_fills_every_texel(sm):
    """The default size with a checker: charts filled, no black gaps, no dark mip bleed."""
    v = deformed_verts()
    img = checker_image()
    tm = bake_atlas(v, sm.faces, sm.face_uvs, img)  # atlas_size=1024 default
    assert tm.texture.shape == (1024, 1024, 3)
    lo = int(np.floor(img.min(axis=(1, 2)).min() * 255)) - 1
    hi = int(np.ceil(img.max(axis=(1, 2)).max() * 255)) + 1
    assert tm.texture.min() >= lo and tm.texture.max() <= hi  # no black (or other) background
    # Box-filtered mip levels stay in the image's colour range too (no dark seams).
    t = tm.texture.astype(np.float64)
    for _ in range(5):
        t = 0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2])
        assert t.min() >= lo - 1e-9
    # Median error at random points is tiny even with the checker's hard edges.
    f, b = surface_samples(np.arange(sm.num_faces), 20)
    auv = np.einsum("nk,nkc->nc", b, tm.uv[tm.faces[f]])
    suv = np.einsum("nk,nkc->nc", b, sm.face_uvs[f])
    err = np.abs(sample_image_bilinear(tm.texture, auv) / 255 - sample_spherical_image(uv_image_to_hwc(img), suv))
    assert np.median(err) < 0.005


def test_bake_texture_mask_and_no_fill(baked, sm):
    v, atlas, tm = baked
    tex, mask = bake_texture(atlas.uv, atlas.faces, sm.face_uvs, smooth_image(), 256, fill=False, return_mask=True)
    assert mask.mean() > 0.4
    assert (tex[~mask].sum(axis=1) == 0).mean() > 0.5  # beyond the gutter: black
    assert (tex[mask].min(axis=1) > 0).all()
    with pytest.raises(ValueError):
        bake_texture(atlas.uv, atlas.faces, sm.face_uvs[:10], smooth_image(), 64)


def test_bake_atlas_rejects_an_atlas_of_other_faces(sm, baked):
    v, atlas, tm = baked
    with pytest.raises(ValueError):
        bake_atlas(v, sm.faces[:, [0, 2, 1]], sm.face_uvs, smooth_image(), 512, atlas=atlas)


# --------------------------------------------------------------------------- TexturedMesh

def test_textured_mesh_validation_and_welding(baked, sm):
    v, atlas, tm = baked
    vw, fw, idx = tm.welded()
    assert vw.shape == (sm.num_verts, 3) and np.allclose(vw[fw], tm.verts[tm.faces])
    n = tm.vertex_normals()
    assert np.allclose(np.linalg.norm(n, axis=1), 1)
    # Split copies share one normal; normals point outwards on this star-shaped blob.
    assert np.allclose(n, n[np.argsort(idx)][np.argsort(np.argsort(idx))])
    assert (np.einsum("ij,ij->i", n, tm.verts) > 0).all()
    with pytest.raises(ValueError):
        TexturedMesh(v, sm.faces, uv=np.zeros((len(v), 2)))  # uv without texture
    with pytest.raises(ValueError):
        TexturedMesh(v, sm.faces + len(v))
    with pytest.raises(ValueError):
        TexturedMesh(v, sm.faces, keypoints=np.zeros((2, 3)), keypoint_names=["a"])
    with pytest.raises(ValueError):
        TexturedMesh(v * np.nan, sm.faces)
    assert TexturedMesh(v, sm.faces, keypoints=np.zeros((2, 3))).keypoint_names == ["kp0", "kp1"]


def test_from_corner_uvs_splits_only_where_uvs_differ(sm):
    v = deformed_verts()
    cuv = np.stack([(sm.face_uvs[..., 0] + 1) / 2, 1 - (sm.face_uvs[..., 1] + 1) / 2], axis=-1)
    tex = np.full((8, 16, 3), 128, np.uint8)
    tm = TexturedMesh.from_corner_uvs(v, sm.faces, cuv, tex)
    assert np.allclose(tm.uv[tm.faces], cuv)
    assert np.allclose(tm.verts[tm.faces], v[sm.faces])
    assert sm.num_verts < tm.num_verts < 3 * sm.num_faces
    assert tm.welded()[0].shape == (sm.num_verts, 3)


# --------------------------------------------------------------------------- OBJ / PLY

def test_obj_reloads_in_trimesh_with_uvs_and_texture(tmp_path, baked):
    import trimesh

    v, atlas, tm = baked
    out = export_mesh(tm, tmp_path / "bird.obj")
    assert [p.name for p in out] == ["bird.obj", "bird.mtl", "bird.png"]
    text = (tmp_path / "bird.obj").read_text()
    assert "mtllib bird.mtl\n" in text and "usemtl bird\n" in text
    assert "map_Kd bird.png" in (tmp_path / "bird.mtl").read_text()
    assert "# keypoint Beak" in text
    m = trimesh.load(tmp_path / "bird.obj", process=False)
    assert len(m.faces) == tm.num_faces
    assert m.visual.uv is not None and m.visual.uv.shape == (len(m.vertices), 2)
    img = np.asarray(m.visual.material.image.convert("RGB"))
    assert np.array_equal(img, tm.texture)
    # Same surface, same colours: per corner, position and texture colour agree.
    corners_pos = m.vertices[m.faces].reshape(-1, 3)
    assert np.allclose(corners_pos, canonical_to_gltf(tm.verts[tm.faces]).reshape(-1, 3), atol=1e-5)
    col_obj = sample_image_bilinear(img, m.visual.uv[m.faces].reshape(-1, 2))
    col_ref = sample_image_bilinear(tm.texture, tm.uv[tm.faces].reshape(-1, 2))
    assert np.abs(col_obj - col_ref).max() < 1.0
    # The OBJ itself is welded: one v per original vertex (watertight).
    assert text.count("\nv ") == 642 and text.count("\nvt ") == tm.num_verts


def test_two_obj_exports_in_one_folder_do_not_clobber(tmp_path, sm):
    import trimesh

    v = deformed_verts()
    a = bake_atlas(v, sm.faces, sm.face_uvs, np.full((3, 8, 16), 0.2, np.float32), 128)
    b = bake_atlas(v, sm.faces, sm.face_uvs, np.full((3, 8, 16), 0.8, np.float32), 128)
    export_mesh(a, tmp_path / "a.obj")
    export_mesh(b, tmp_path / "b.obj")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mtl", "a.obj", "a.png", "b.mtl", "b.obj", "b.png"]
    ia = np.asarray(trimesh.load(tmp_path / "a.obj").visual.material.image.convert("RGB"))
    ib = np.asarray(trimesh.load(tmp_path / "b.obj").visual.material.image.convert("RGB"))
    assert np.all(ia == 51) and np.all(ib == 204)


def test_untextured_obj_and_vertex_colours(tmp_path, sm):
    import trimesh

    v = deformed_verts()
    cols = np.tile(np.array([[10, 200, 30]], np.uint8), (len(v), 1))
    tm = TexturedMesh(v, sm.faces, vertex_colors=cols, name="mean shape")
    out = export_mesh(tm, tmp_path / "mean.obj")
    assert [p.name for p in out] == ["mean.obj", "mean.mtl"]
    m = trimesh.load(tmp_path / "mean.obj", process=False)
    assert m.vertices.shape == (642, 3) and len(m.faces) == 1280
    assert "o mean_shape" in (tmp_path / "mean.obj").read_text()


def test_ply_vertex_colours_are_baked_from_the_texture(tmp_path, sm, baked):
    import trimesh

    v, atlas, tm = baked
    export_mesh(tm, tmp_path / "bird.ply")
    m = trimesh.load(tmp_path / "bird.ply", process=False)
    assert m.vertices.shape == (sm.num_verts, 3) and len(m.faces) == sm.num_faces
    assert np.allclose(m.vertices, canonical_to_gltf(v), atol=1e-5)
    assert np.allclose(m.vertices[m.faces], canonical_to_gltf(v[sm.faces]), atol=1e-5)
    col = m.visual.vertex_colors[:, :3].astype(np.float64) / 255
    # Away from the poles, each vertex has one sphere UV: compare to the image there.
    xy = np.linalg.norm(sm.verts[:, :2], axis=1)
    ok = xy > 0.05
    ref = sample_spherical_image(uv_image_to_hwc(smooth_image()), sphere_uv(sm.verts[ok]))  # template UVs
    assert np.abs(col[ok] - ref).max() < 0.03
    head = (tmp_path / "bird.ply").read_bytes().split(b"end_header")[0]
    assert b"comment keypoint Beak" in head and b"property uchar red" in head


def test_canonical_frame_option(tmp_path, baked):
    import trimesh

    v, atlas, tm = baked
    export_mesh(tm, tmp_path / "c.ply", frame="canonical")
    assert np.allclose(trimesh.load(tmp_path / "c.ply", process=False).vertices, v, atol=1e-5)
    with pytest.raises(CmrError):
        export_mesh(tm, tmp_path / "c.ply", frame="zup")


# --------------------------------------------------------------------------- errors, atomicity

def test_export_errors(tmp_path, baked):
    v, atlas, tm = baked
    with pytest.raises(CmrError, match="unknown mesh format"):
        export_mesh(tm, tmp_path / "bird.stl")
    (tmp_path / "dir.glb").mkdir()
    with pytest.raises(CmrError, match="folder"):
        export_mesh(tm, tmp_path / "dir.glb")
    (tmp_path / "x.png").mkdir()
    with pytest.raises(CmrError, match="folder"):
        export_mesh(tm, tmp_path / "x.obj")
    out = export_mesh(tm, tmp_path / "new" / "deeper" / "bird.glb")  # folders created
    assert out[0].is_file()
    assert output_files(tmp_path / "a.obj") == [tmp_path / "a.obj", tmp_path / "a.mtl", tmp_path / "a.png"]
    assert output_files(tmp_path / "a.GLB") == [tmp_path / "a.GLB"]


@pytest.mark.parametrize("name", ["bird.glb", "bird.obj", "bird.ply"])
def test_a_failing_write_leaves_previous_files_intact(tmp_path, baked, monkeypatch, name):
    v, atlas, tm = baked
    files = export_mesh(tm, tmp_path / name)
    before = {p: p.read_bytes() for p in files}
    other = TexturedMesh(tm.verts * 2, tm.faces, uv=tm.uv, texture=255 - tm.texture, source_index=tm.source_index)
    calls = []

    def failing_fsync(fd):
        calls.append(fd)
        if len(calls) == len(files):  # the last file of the set fails
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(CmrError, match="previous file left intact"):
        export_mesh(other, tmp_path / name)
    monkeypatch.undo()
    assert {p: p.read_bytes() for p in files} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in files)  # no temp files left
