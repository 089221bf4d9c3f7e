"""Correctness of the renderer: ray-cast masks, the dense reference, finite differences."""

import math

import numpy as np
import pytest
import torch
import trimesh

from cmr_cli.camera import euler_to_rotmat, project_with_depth, rotmat_to_quat
from cmr_cli.mesh import symmetric_icosphere
from cmr_cli.render import (Fragments, RasterSettings, ShadingSettings, hard_silhouette,
                            pixel_centres, rasterize, rasterize_dense, render_silhouette,
                            render_textured, soft_silhouette)


@pytest.fixture(autouse=True)
def one_thread():
    """Small workloads: on a shared 2-core machine one thread is faster (and steadier)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def cameras(angles, scale=0.8, trans=(0.0, 0.0), dtype=torch.float64):
    """``(N, 7)`` cameras from ``(azimuth, elevation, roll)`` triples in radians."""
    a = torch.tensor(angles, dtype=dtype)
    q = rotmat_to_quat(euler_to_rotmat(a[:, 0], a[:, 1], a[:, 2]))
    n = a.shape[0]
    return torch.cat([torch.full((n, 1), scale, dtype=dtype),
                      torch.tensor(trans, dtype=dtype).expand(n, 2), q], dim=1)


def project(verts: np.ndarray, cams: torch.Tensor) -> torch.Tensor:
    """``(N, V, 3)`` projected copies of ``verts (V, 3)`` under ``cams (N, 7)``."""
    v = torch.as_tensor(verts, dtype=cams.dtype)[None].expand(cams.shape[0], -1, -1)
    return project_with_depth(v, cams)


def bumpy_sphere(level=3, seed=0):
    """A non-convex, asymmetric star-shaped mesh: the icosphere with a bumpy radius."""
    m = symmetric_icosphere(level)
    v = m.verts
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(3, 3))
    r = 1 + 0.25 * np.sin(v @ k[0] * 3) * np.cos(v @ k[1] * 2) + 0.1 * (v @ k[2])
    return v * r[:, None], m.faces


def meshes():
    sphere = symmetric_icosphere(3)
    torus = trimesh.creation.torus(0.7, 0.3)
    box = trimesh.creation.box((1.2, 0.8, 1.0))
    return {"icosphere": (sphere.verts, sphere.faces), "bumpy": bumpy_sphere(),
            "torus": (np.asarray(torus.vertices), np.asarray(torus.faces)),
            "box": (np.asarray(box.vertices), np.asarray(box.faces))}


def raycast_mask(projected: np.ndarray, faces: np.ndarray, H: int, W: int) -> np.ndarray:
    """``(H, W)`` bool: orthographic rays along +depth through the pixel centres that hit
    the mesh, cast by trimesh (independent of the renderer)."""
    mesh = trimesh.Trimesh(projected, faces, process=False)
    xs = (np.arange(W) + 0.5) / W * 2 - 1
    ys = (np.arange(H) + 0.5) / H * 2 - 1
    gx, gy = np.meshgrid(xs, ys)
    origins = np.stack([gx.ravel(), gy.ravel(), np.full(H * W, -100.0)], axis=1)
    dirs = np.tile([0.0, 0.0, 1.0], (H * W, 1))
    return mesh.ray.intersects_any(origins, dirs).reshape(H, W)


def iou(a, b):
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    return (a & b).sum() / max((a | b).sum(), 1)


VIEWS = [(0.3, 0.4, 0.1), (2.0, -0.7, 0.5), (-1.2, 1.1, -0.3)]


@pytest.mark.parametrize("name", ["icosphere", "bumpy", "torus", "box"])
def test_hard_silhouette_matches_raycast(name):
    verts, faces = meshes()[name]
    cams = cameras(VIEWS, scale=0.7, trans=(0.05, -0.03))
    pv = project(verts, cams)
    f = torch.as_tensor(faces)
    hard = hard_silhouette(rasterize(pv.float(), f, RasterSettings(256, faces_per_pixel=1,
                                                                    blur_radius=0.0)))
    blurred = hard_silhouette(rasterize(pv.float(), f, RasterSettings(256, faces_per_pixel=4)))
    for b in range(len(VIEWS)):
        ref = raycast_mask(pv[b].numpy(), faces, 256, 256)
        assert ref.sum() > 2000
        assert iou(hard[b].numpy(), ref) >= 0.995
        assert iou(blurred[b].numpy(), ref) >= 0.995


def test_culling_keeps_front_faces():
    m = symmetric_icosphere(3)
    pv = project(m.verts, cameras(VIEWS)).float()
    f = torch.as_tensor(m.faces)
    s = RasterSettings(96, faces_per_pixel=2, blur_radius=0.0)
    both = rasterize(pv, f, s)
    front = rasterize(pv, f, RasterSettings(96, faces_per_pixel=2, blur_radius=0.0,
                                            cull_backfaces=True))
    # The convex closed mesh has two layers; culling leaves the nearer one.
    assert torch.equal(hard_silhouette(both), hard_silhouette(front))
    inside = hard_silhouette(both) > 0
    assert torch.equal(both.pix_to_face[..., 0][inside], front.pix_to_face[..., 0][inside])
    assert (front.pix_to_face[..., 1] == -1).all()
    assert (both.zbuf[..., 0][inside] < both.zbuf[..., 1][inside]).all()


def test_two_sided_ignores_winding():
    # The release's face list reverses the winding of the mirrored half.
    m = symmetric_icosphere(3)
    pv = project(m.verts, cameras(VIEWS)).float()
    s = RasterSettings(64)
    outward, twin = torch.as_tensor(m.faces), torch.as_tensor(m.faces_twin_order)
    assert not torch.equal(outward, twin)
    torch.testing.assert_close(render_silhouette(pv, outward, s), render_silhouette(pv, twin, s))
    a, b = rasterize(pv, outward, s), rasterize(pv, twin, s)
    covered = hard_silhouette(a) > 0
    assert torch.equal(covered, hard_silhouette(b) > 0)
    # The same front face (near ties among the other slots may swap in float32).
    assert torch.equal(a.pix_to_face[..., 0][covered], b.pix_to_face[..., 0][covered])
    torch.testing.assert_close(soft_silhouette(a, s.sigma), soft_silhouette(b, s.sigma),
                               rtol=0, atol=1e-4)


def _fragments_close(a: Fragments, b: Fragments):
    assert torch.equal(a.pix_to_face, b.pix_to_face)
    for x, y in zip(a[1:], b[1:]):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5)


def _random_weights(frags: Fragments, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(x.shape, generator=g, dtype=x.dtype) for x in frags[1:]]


@pytest.mark.parametrize("settings", [
    RasterSettings((37, 45), faces_per_pixel=5, sigma=3e-4),
    RasterSettings((32, 32), faces_per_pixel=2, blur_radius=0.0, tile_size=8),
    RasterSettings((29, 40), faces_per_pixel=12, sigma=1e-4, cull_backfaces=True, tile_size=3),
    RasterSettings((33, 31), faces_per_pixel=1, sigma=2e-4),  # one slot: chosen with min, not topk
])
def test_dense_reference_agrees(settings):
    verts, faces = bumpy_sphere(level=2)
    cams = cameras([(0.4, 0.3, 0.2), (2.5, -0.4, 1.0)], scale=0.75, trans=(0.1, 0.0))
    pv = project(verts, cams).requires_grad_()
    f = torch.as_tensor(faces)
    fast, dense = rasterize(pv, f, settings), rasterize_dense(pv, f, settings)
    assert (fast.pix_to_face >= 0).sum() > 500
    _fragments_close(fast, dense)
    for w, name in zip(_random_weights(fast), ("bary", "zbuf", "dists")):
        gf, = torch.autograd.grad((getattr(fast, name) * w).sum(), pv, retain_graph=True)
        gd, = torch.autograd.grad((getattr(dense, name) * w).sum(), pv, retain_graph=True)
        scale = gd.abs().max()
        assert scale > 0, name
        torch.testing.assert_close(gf, gd, rtol=1e-4, atol=1e-4 * scale)


def _dense_soft_silhouette(verts, faces, settings):
    """Reference for render_silhouette: every face within the blur radius, from the dense
    rasteriser with enough slots for every candidate."""
    s = RasterSettings(settings.image_size, faces_per_pixel=faces.shape[0], sigma=settings.sigma,
                       eps=settings.eps, blur_radius=settings.blur_radius)
    fr = rasterize_dense(verts, faces, s)
    keep = (fr.pix_to_face >= 0) & (fr.dists <= s.radius ** 2)
    p = torch.sigmoid(-fr.dists / s.sigma)
    return 1 - torch.where(keep, 1 - p, 1.0).prod(-1)


def test_render_silhouette_matches_dense_reference():
    verts, faces = bumpy_sphere(level=1)
    f = torch.as_tensor(faces)
    pv = project(verts, cameras([(0.4, 0.3, 0.2), (2.5, -0.4, 1.0)])).requires_grad_()
    s = RasterSettings((30, 34), sigma=4e-4)
    fast, ref = render_silhouette(pv, f, s), _dense_soft_silhouette(pv, f, s)
    assert ((fast > 0.01) & (fast < 0.99)).sum() > 50
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)
    w = torch.randn_like(fast)
    gf, = torch.autograd.grad((fast * w).sum(), pv)
    gd, = torch.autograd.grad((ref * w).sum(), pv)
    torch.testing.assert_close(gf, gd, rtol=1e-4, atol=1e-4 * gd.abs().max())
    # From fragments: the same up to the bevelled corners' sub-eps weights.
    frag = soft_silhouette(rasterize(pv, f, RasterSettings((30, 34), faces_per_pixel=40,
                                                           sigma=4e-4)), 4e-4)
    assert (frag - fast).abs().max() < 2e-3


def _two_triangles():
    v = torch.tensor([[[-0.6, -0.5, 0.2], [0.55, -0.35, 0.3], [-0.1, 0.6, 0.1],
                       [0.1, -0.6, 0.5], [0.7, 0.5, 0.0], [-0.5, 0.3, 0.4]]], dtype=torch.float64)
    return v, torch.tensor([[0, 1, 2], [3, 4, 5]])


@pytest.fixture(params=["dense", "pairs"])
def chunk_mode(request, monkeypatch):
    """Every chunk evaluated densely, or from its lists of passing pairs (``_SPARSE_MAX``,
    which the rasteriser and the fused silhouette share: 0 forces the one, 1 the other)."""
    from cmr_cli.render import raster

    limit = 0.0 if request.param == "dense" else 1.0
    monkeypatch.setattr(raster, "_SPARSE_MAX", limit)
    return request.param


def test_soft_silhouette_gradcheck(chunk_mode):
    v, f = _two_triangles()
    s = RasterSettings((9, 11), faces_per_pixel=4, sigma=2e-2)
    assert torch.autograd.gradcheck(lambda x: render_silhouette(x, f, s), (v.requires_grad_(),))
    assert torch.autograd.gradcheck(lambda x: render_silhouette(x, f, RasterSettings((9, 11), sigma=2e-2)).sum(0),
                                    (v,))
    assert torch.autograd.gradcheck(lambda x: soft_silhouette(rasterize(x, f, s), s.sigma),
                                    (v,))


def test_textured_image_gradcheck():
    v, f = _two_triangles()
    uvs = torch.tensor([[[-0.9, -0.8], [0.7, -0.6], [0.0, 0.9]],
                        [[0.2, 0.1], [0.9, 0.8], [-0.5, 0.4]]], dtype=torch.float64)
    tex = torch.rand(1, 2, 4, 6, dtype=torch.float64, requires_grad=True)
    s = RasterSettings((8, 9), faces_per_pixel=3, sigma=2e-2)

    def image(x, t):
        return render_textured(x, f, uvs, t, s, ShadingSettings("flat", background=(0.3, 0.6))).image

    assert torch.autograd.gradcheck(image, (v.requires_grad_(), tex))


def test_textured_colour_and_layout():
    # A square facing the camera, UVs spanning the texture: the image is the texture.
    v = torch.tensor([[[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]]])
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    uvs = v[0, :, :2][f]
    tex = torch.rand(1, 3, 16, 16)
    r = render_textured(v, f, uvs, tex, RasterSettings(16, blur_radius=0.0), alpha="hard")
    torch.testing.assert_close(r.image, tex, rtol=1e-4, atol=1e-4)
    assert (r.alpha == 1).all() and (r.depth == 0).all()
    torch.testing.assert_close(r.normals[0, :, 5, 5], torch.tensor([0.0, 0.0, -1.0]))
    # Off the mesh: background.
    small = v * torch.tensor([0.5, 0.5, 1.0])
    r = render_textured(small, f, uvs, tex, RasterSettings(16, blur_radius=0.0),
                        ShadingSettings(background=(0.25, 0.5, 0.75)), alpha="hard")
    torch.testing.assert_close(r.image[0, :, 0, 0], torch.tensor([0.25, 0.5, 0.75]))
    assert (r.alpha[0, 4:12, 4:12] == 1).all() and (r.alpha[0, :4] == 0).all()


def test_pixel_convention_and_empty_views():
    # One small triangle around the centre of pixel (2, 5) of a 4 x 8 image.
    x, y = pixel_centres(8)[5].item(), pixel_centres(4)[2].item()
    v = torch.tensor([[[x - 0.05, y - 0.05, 0.0], [x + 0.05, y - 0.05, 0.0],
                       [x, y + 0.05, 0.0]]])
    f = torch.tensor([[0, 1, 2]], dtype=torch.int32)
    fr = rasterize(v, f, RasterSettings((4, 8), faces_per_pixel=2, blur_radius=0.0))
    assert fr.pix_to_face.shape == (1, 4, 8, 2)
    hit = (fr.pix_to_face[..., 0] == 0).nonzero().tolist()
    assert hit == [[0, 2, 5]]
    assert torch.allclose(fr.bary[0, 2, 5, 0].sum(), torch.tensor(1.0))
    # Outside the image, or degenerate: nothing.
    for w in (v + 5.0, v * torch.tensor([1.0, 0.0, 1.0])):
        fr = rasterize(w, f, RasterSettings((4, 8)))
        assert (fr.pix_to_face == -1).all() and (fr.dists == -1).all()
        assert (render_silhouette(w, f, RasterSettings((4, 8))) == 0).all()
    # No faces at all: the background.
    none = torch.zeros(0, 3, dtype=torch.long)
    r = render_textured(v, none, torch.zeros(0, 3, 2), torch.rand(1, 3, 4, 4),
                        RasterSettings((4, 8)), ShadingSettings("lambert", background=(0.1, 0.2, 0.3)))
    assert (r.alpha == 0).all() and (r.fragments.pix_to_face == -1).all()
    background = torch.tensor([0.1, 0.2, 0.3]).view(1, 3, 1, 1).expand(1, 3, 4, 8)
    torch.testing.assert_close(r.image, background)


def test_float32_matches_float64():
    verts, faces = bumpy_sphere(level=3)
    pv = project(verts, cameras(VIEWS[:2]))
    f = torch.as_tensor(faces)
    s = RasterSettings(64)
    a64, a32 = render_silhouette(pv, f, s), render_silhouette(pv.float(), f, s)
    assert (a64 - a32.double()).abs().max() < 1e-4
    h64, h32 = hard_silhouette(rasterize(pv, f, s)), hard_silhouette(rasterize(pv.float(), f, s))
    assert (h64 != h32.double()).float().mean() < 1e-3


def test_textured_one_fragment_and_given_alpha_give_the_same_image():
    """``render_textured`` reads only the front fragment, so K = 1 gives the image of
    K = 4 (the same front faces; K = 1 evaluates them pixel by pixel, K > 1 in one matrix
    product per chunk, so the values agree to rounding); a coverage tensor passed as
    ``alpha`` is used as it is (the training objective passes its mask term's soft
    silhouette), and the texture still gets its gradient."""
    v, f = bumpy_sphere()
    pv = project(v, cameras(VIEWS)).float()
    f = torch.as_tensor(f)
    m = symmetric_icosphere(3)
    uvs = torch.as_tensor(m.face_uvs).float()
    tex = torch.rand(pv.shape[0], 3, 16, 32, generator=torch.Generator().manual_seed(0))
    s4, s1 = RasterSettings(48, faces_per_pixel=4), RasterSettings(48, faces_per_pixel=1)
    ref = render_textured(pv, f, uvs, tex, s4)
    one = render_textured(pv, f, uvs, tex, s1, ShadingSettings("lambert"))
    four = render_textured(pv, f, uvs, tex, s4, ShadingSettings("lambert"))
    assert torch.equal(one.fragments.pix_to_face[..., 0], four.fragments.pix_to_face[..., 0])
    torch.testing.assert_close(one.image, four.image, rtol=1e-5, atol=1e-5)
    sil = render_silhouette(pv, f, s4)
    t = tex.clone().requires_grad_(True)
    given = render_textured(pv, f, uvs, t, s1, alpha=sil)
    torch.testing.assert_close(given.image, ref.image, rtol=1e-5, atol=1e-5)
    assert given.alpha is not None and torch.equal(given.alpha, sil)
    given.image.sum().backward()
    assert t.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="alpha tensor"):
        render_textured(pv, f, uvs, tex, s1, alpha=sil[:, :-1])


def test_chunks_shared_between_threads_give_the_same_result():
    """With two intra-op threads the chunks of a call are shared between two Python
    threads (``_map_chunks``); values and gradients equal the one-thread loop's (float64:
    the gradients are summed in another order)."""
    from cmr_cli.render import threads as raster

    v, f = bumpy_sphere()
    pv = project(v, cameras(VIEWS)).double()
    f = torch.as_tensor(f)
    s = RasterSettings(96, faces_per_pixel=3, sigma=1e-3, chunk_size=1 << 12)  # many chunks
    calls = []
    real = raster._map_chunks

    def spy(fn, items, device):
        calls.append(len(items))
        return real(fn, items, device)

    def run(threads):
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            x = pv.clone().requires_grad_(True)
            sil = render_silhouette(x, f, s)
            (sil * torch.linspace(0, 1, 96, dtype=torch.float64)).sum().backward()
            y = pv.clone().requires_grad_(True)
            fr = rasterize(y, f, s)
            (fr.bary.sum() + fr.zbuf.sum() + fr.dists.sum()).backward()
            return sil, x.grad, fr, y.grad
        finally:
            torch.set_num_threads(before)

    one = run(1)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with torch.inference_mode():  # helper threads would not be in inference mode: no split
            torch.testing.assert_close(render_silhouette(pv, f, s), one[0], rtol=0, atol=0)
        with torch.no_grad():
            torch.testing.assert_close(render_silhouette(pv, f, s), one[0], rtol=0, atol=0)
    finally:
        torch.set_num_threads(before)
    raster._map_chunks = spy
    try:
        two = run(2)
    finally:
        raster._map_chunks = real
    assert calls and min(calls) > 4  # the calls had several chunks to share
    assert torch.equal(one[0], two[0])  # every op of a chunk runs on one thread
    torch.testing.assert_close(two[1], one[1], rtol=1e-10, atol=1e-12)
    assert torch.equal(one[2].pix_to_face, two[2].pix_to_face)
    for a, b in zip(one[2][1:], two[2][1:]):
        assert torch.equal(a, b)
    torch.testing.assert_close(two[3], one[3], rtol=1e-10, atol=1e-12)


def test_chunk_plan_covers_the_lists_and_shares_them_evenly():
    """The chunk planner: runs of tiles in order up to the first empty one, each within
    the pair budget (or a single tile), padded to its first (longest) list; with two
    threads an even number of chunks wherever a slightly smaller size allows it."""
    from cmr_cli.render.bins import _plan_chunks

    g = torch.Generator().manual_seed(3)
    for trial in range(20):
        n = int(torch.randint(5, 400, (1,), generator=g))
        counts = sorted(torch.randint(1, 40, (n,), generator=g).tolist(), reverse=True) + [0] * 7
        budget = int(torch.randint(200, 20000, (1,), generator=g))
        for threads in (1, 2, 3):
            plan = _plan_chunks(counts, 16, budget, threads)
            assert sum(C for C, _ in plan) == n  # every non-empty tile, no empty one
            i = 0
            for C, M in plan:
                assert M == counts[i] and C >= 1 and (C == 1 or C * M * 16 <= budget)
                i += C
            if threads == 1:
                assert plan == _plan_chunks(counts, 16, budget, 2) or len(plan) % 2
    assert _plan_chunks([0, 0], 16, 1000, 2) == []
    # 23 equal chunks at the full size become an even number of smaller ones for two threads
    counts = [10] * 230
    assert len(_plan_chunks(counts, 16, 1600, 1)) == 23 and len(_plan_chunks(counts, 16, 1600, 2)) % 2 == 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_silhouette_counts_faces_at_exactly_the_blur_radius(dtype):
    """A face counts where ``d <= r ** 2``, the boundary included: with ``r = 0`` a pixel
    centre exactly on the edge two triangles share gets ``q = 1/2`` from each face, so
    alpha 3/4 (the fragments' silhouette agrees there)."""
    v = torch.tensor([[[0., -0.8, 1.], [0.8, 0.8, 1.], [0., 0.8, 1.], [-0.8, 0.8, 1.]]], dtype=dtype)
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    s = RasterSettings(5, faces_per_pixel=4, sigma=1e-2, blur_radius=0.0)
    col = render_silhouette(v, f, s)[0, 1:4, 2]  # centres at x = 0, between the end corners
    assert torch.equal(col, torch.full_like(col, 0.75)), col
    frags = soft_silhouette(rasterize(v, f, s), s.sigma)[0, 1:4, 2]
    torch.testing.assert_close(col, frags, rtol=0, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("sigma", [1e-4, 1e-5])
def test_silhouette_front_is_the_silhouette_and_the_first_fragment(dtype, sigma, chunk_mode):
    """``rasterize_silhouette_front`` (one binning, one evaluation per chunk) gives exactly
    ``rasterize_silhouette``'s alpha, its gradient, and ``rasterize``'s first fragment at
    ``faces_per_pixel=1``; the fragments carry no gradient. The views leave empty tiles,
    the bumpy mesh folds over itself (covering faces behind covering faces), and the chunk
    size makes several chunks."""
    from cmr_cli.render import SilhouetteFront, rasterize_silhouette, rasterize_silhouette_front

    v, f = bumpy_sphere()
    pv = project(0.7 * v, cameras(VIEWS, scale=0.6, trans=(0.2, -0.1))).to(dtype)
    f = torch.as_tensor(f)
    s = RasterSettings((40, 52), faces_per_pixel=6, sigma=sigma, chunk_size=1 << 12)
    w = torch.rand(pv.shape[0], 40, 52, generator=torch.Generator().manual_seed(1)).to(dtype)
    x, y = pv.clone().requires_grad_(True), pv.clone().requires_grad_(True)
    got = rasterize_silhouette_front(x, f, s)
    assert isinstance(got, SilhouetteFront)
    ref = rasterize_silhouette(y, f, s)
    assert torch.equal(got.alpha, ref)
    assert 0 < (got.alpha > 0.5).float().mean() < 0.9  # empty tiles and covered ones
    first = rasterize(pv, f, RasterSettings((40, 52), faces_per_pixel=1, sigma=sigma, chunk_size=1 << 12))
    for name in Fragments._fields:
        a, b = getattr(got.front, name), getattr(first, name)
        assert a.shape == b.shape and torch.equal(a, b), name
        assert not a.requires_grad
    assert (got.front.pix_to_face >= 0).any() and (got.front.pix_to_face < 0).any()
    (got.alpha * w).sum().backward()
    (ref * w).sum().backward()
    assert torch.equal(x.grad, y.grad)


def test_objective_with_one_pass_equals_two_renders():
    """The objective's mask term and textured render share one pass
    (``Renderer.silhouette_front``) when the texture renders at the mask's size: the loss
    terms and every gradient equal those of the renderer without it (the base class's
    ``silhouette_front``: the mask alone, and ``textured`` rasterises again)."""
    from cmr_cli.losses import LossWeights
    from cmr_cli.model import MeshTopology, ModelOutput
    from cmr_cli.render import RasterRenderer
    from cmr_cli.render.renderer import Renderer
    from cmr_cli.train.objective import Objective

    class TwoPass(RasterRenderer):
        silhouette_front = Renderer.silhouette_front

    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(2), 3)
    g = torch.Generator().manual_seed(0)
    B, V, S = 3, topo.verts.shape[0], 64
    verts = torch.as_tensor(topo.verts).float()[None] * 0.8 + 0.03 * torch.randn(B, V, 3, generator=g)
    uv = torch.rand(B, 3, 16, 32, generator=g)
    cam = cameras(VIEWS[:B], scale=0.7).float()
    image, mask = torch.rand(B, 3, S, S, generator=g), (torch.rand(B, S, S, generator=g) > 0.5).float()
    kp = torch.cat([torch.rand(B, 3, 2, generator=g) - 0.5, torch.ones(B, 3, 1)], -1)

    def run(renderer):
        v, t = verts.clone().requires_grad_(True), uv.clone().requires_grad_(True)
        out = ModelOutput(latent=torch.zeros(B, 4), delta=v - verts, verts=v, mean_verts=verts[0], cam=cam,
                          vert2kp=torch.full((3, V), 1.0 / V), kp3d=v[:, :3], tex_flow=torch.zeros(B, 8, 8, 2),
                          uv_image=t, cam_head=None)
        obj = Objective(topo, LossWeights(), renderer=renderer)
        res = obj(out, image, mask, kp, cam)
        res.total.backward()
        return res, v.grad, t.grad

    (one, gv1, gt1), (two, gv2, gt2) = run(RasterRenderer(sigma=1e-5)), run(TwoPass(sigma=1e-5))
    assert one.terms.keys() == two.terms.keys() and "tex" in one.terms
    for k in one.terms:
        assert torch.equal(one.terms[k], two.terms[k]), k
    assert torch.equal(one.tex_pred, two.tex_pred)
    assert torch.equal(gv1, gv2) and torch.equal(gt1, gt2) and gt1.abs().sum() > 0


def test_dense_and_pair_list_chunks_agree(monkeypatch):
    """A chunk is evaluated densely or from its list of passing pairs depending on how many
    pass (``_SPARSE_MAX``); both give the same silhouette, gradients and front fragments
    (float64: up to summation order), also mixed in one call (here 46-81% of a chunk's
    pairs pass, so a limit of 0.6 mixes them)."""
    from cmr_cli.render import raster, rasterize_silhouette_front, silhouette

    v, f = bumpy_sphere()
    pv = project(v, cameras(VIEWS, scale=0.6)).double()
    f = torch.as_tensor(f)
    s = RasterSettings(64, sigma=1e-3, chunk_size=1 << 12)
    w = torch.rand(pv.shape[0], 64, 64, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    kinds = []
    real = silhouette._chunk_silhouette

    def spy(*a, **k):
        kinds.append("pairs")
        return real(*a, **k)

    def run(limit):
        monkeypatch.setattr(raster, "_SPARSE_MAX", limit)
        x = pv.clone().requires_grad_(True)
        r = rasterize_silhouette_front(x, f, s)
        (r.alpha * w).sum().backward()
        k1 = rasterize(pv, f, RasterSettings(64, faces_per_pixel=1, sigma=1e-3, chunk_size=1 << 12))
        return r, x.grad, k1

    monkeypatch.setattr(silhouette, "_chunk_silhouette", spy)
    (dense, g_dense, k_dense), (pairs, g_pairs, k_pairs) = run(0.0), run(1.0)
    n_pairs = len(kinds)
    kinds.clear()
    mixed, g_mixed, _ = run(0.6)
    assert n_pairs > 4 and 0 < len(kinds) < n_pairs  # both kinds in one call
    for got, grad, k1 in ((pairs, g_pairs, k_pairs), (mixed, g_mixed, None)):
        torch.testing.assert_close(got.alpha, dense.alpha, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(grad, g_dense, rtol=1e-9, atol=1e-9)
        assert torch.equal(got.front.pix_to_face, dense.front.pix_to_face)
        for a, b in zip(got.front[1:], dense.front[1:]):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
    assert torch.equal(k_pairs.pix_to_face, pairs.front.pix_to_face)
    assert torch.equal(k_dense.pix_to_face, dense.front.pix_to_face)


def test_renders_line_up_with_the_crop_at_any_render_size():
    """The vis grid renders at its cell size with the crop's half-pixel shift (1 / S for an
    S px crop): the silhouette's centroid lands where the release's keypoint convention
    (``x_n = 2 x / S - 1``, ``x`` a pixel index) puts the projected centre, at every size;
    shifting by 1 / size instead drifts by half a crop pixel minus half a render pixel."""
    from cmr_cli.mesh import symmetric_icosphere
    from cmr_cli.render import RasterRenderer, to_render_ndc

    m = symmetric_icosphere(3)
    v = torch.tensor(np.asarray(m.verts), dtype=torch.float32)[None] * 0.5
    f = torch.tensor(np.asarray(m.faces), dtype=torch.int64)
    cam = torch.tensor([[0.8, 0.05, -0.03, 1.0, 0.0, 0.0, 0.0]])
    S, r = 32, RasterRenderer()

    def centre(size, shift):
        a = r.coverage(to_render_ndc(v, cam, shift), f, size)[0].numpy()
        ys, xs = np.mgrid[:size, :size]
        return np.array([(xs * a).sum(), (ys * a).sum()]) / a.sum()  # pixel indices of `size`

    want = (np.array([0.05, -0.03]) + 1) * S / 2  # pixel indices of the S crop
    for size in (64, 128, 256):
        got = (centre(size, S) + 0.5) * S / size - 0.5  # back to S-crop pixel indices
        assert np.abs(got - want).max() < 0.03, (size, got, want)
        off = (centre(size, size) + 0.5) * S / size - 0.5
        assert np.abs(off - want).min() > 0.5 * (1 - S / size) - 0.03
