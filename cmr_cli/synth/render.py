"""Ray-cast rendering of one synthetic image with its annotation and ground truth.

Independent of the project's differentiable renderer: images, masks and keypoint
visibility come from ray casting (:mod:`cmr_cli.synth.raycast`: embree, or trimesh's
intersector without it) with orthographic rays.

Camera (the SfM file convention): a canonical point ``X`` lands at 0-indexed pixel
``x_pix0 = scale * (rot @ X)[:2] + trans`` (x right, y down; pixel centres at integers);
the camera looks along +z of the camera frame ``rot @ X``, smaller z is nearer. Pixel
``(i, j)`` is the orthographic ray through camera-frame ``((i - tx) / s, (j - ty) / s)``
along +z; the mask is 1 where that ray (through the pixel centre) hits the bird.

Visibility: keypoint ``k`` is visible when it projects inside the image and the first
surface hit by its ray is not nearer than the keypoint by more than :data:`VIS_EPS`
(canonical units; the bird is about 2 across).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import appearance as A
from . import bird as B

VIS_EPS = 0.08          # depth slack of the visibility test, canonical units (4% of the bird)
NOISE_FRAC = 0.006      # std of the annotation noise, fraction of max(bbox w, h)
MIN_VISIBLE = 6         # views with fewer visible keypoints are redrawn
TRUNC_P = 0.08          # fraction of images cut by the border


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def view_rotation(azimuth_deg: float, elevation_deg: float, roll_deg: float,
                  frame: np.ndarray | None = None) -> np.ndarray:
    """Canonical -> camera rotation for a viewpoint given in the object's upright design frame.

    ``R = Rz(roll) Rx(elevation + 90) Rz(azimuth) A^T`` where ``A`` is the design ->
    canonical rotation (``frame``; the bird's by default). Azimuth 0 looks at the object's
    front (a bird's face), 90 at its right side, 180 at its back and 270 at its left side;
    positive elevation looks down on it; roll turns the image. This is the camera of the
    fixed frame of :func:`~cmr_cli.synth.bird.design_to_canonical`; an instance's own
    canonical frame needs ``view_rotation(...) @ instance.posture.T`` (what :func:`render` uses).
    """
    A_ = B.canonical_transform()[0] if frame is None else frame
    R = rot_z(np.deg2rad(roll_deg)) @ rot_x(np.deg2rad(elevation_deg + 90.0)) @ rot_z(np.deg2rad(azimuth_deg))
    return R @ A_.T


@dataclass
class Rendered:
    """One rendered image and everything known about it."""

    image: np.ndarray        # (H, W, 3) uint8 RGB
    mask: np.ndarray         # (H, W) uint8 0/1
    bbox: np.ndarray         # (4,) 1-indexed inclusive x1 y1 x2 y2
    parts: np.ndarray        # (3, K) 1-indexed x, y, vis (invisible: 0, 0, 0)
    rot: np.ndarray
    scale: float
    trans: np.ndarray
    keypoints2d: np.ndarray  # (K, 2) exact 0-indexed projections
    visible: np.ndarray      # (K,) bool
    azimuth: float
    elevation: float
    roll: float
    truncated: bool
    bird: B.Bird             # the instance (a Bird, or a loft.Instance for the other categories)


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (parts are not welded, so each part is smooth)."""
    tri = verts[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(verts)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / (np.linalg.norm(vn, axis=1, keepdims=True) + 1e-12)


class _Caster:
    def __init__(self, bird):
        self.rc = bird.caster
        self.vn = vertex_normals(bird.verts, bird.faces)
        self.tri = bird.verts[bird.faces]

    def cast(self, origins, dirs):
        """First hits: (ray_index, face_index, location)."""
        return self.rc.first_hits(origins, dirs)


def _rays(rot, scale, trans, px, py, z0):
    cam = np.stack([(px - trans[0]) / scale, (py - trans[1]) / scale, np.full(px.shape, z0)], axis=1)
    origins = cam @ rot          # rot.T @ cam
    dirs = np.broadcast_to(rot[2], origins.shape)
    return origins, np.ascontiguousarray(dirs)


def _barycentric(tri, p):
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = (v0 * v0).sum(1)
    d01 = (v0 * v1).sum(1)
    d11 = (v1 * v1).sum(1)
    d20 = (v2 * v0).sum(1)
    d21 = (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) < 1e-30, 1e-30, den)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return np.clip(np.stack([1 - v - w, v, w], axis=1), 0, 1)


def _shade(caster, bird, pal, light, rot, faces_hit, loc, albedo=A.albedo):
    bary = _barycentric(caster.tri[faces_hit], loc)
    f = bird.faces[faces_hit]
    n = (caster.vn[f] * bary[..., None]).sum(1)
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    local = (bird.local[f] * bary[..., None]).sum(1)
    alb = albedo(pal, bird, bird.face_part[faces_hit], local, loc)
    nc = n @ rot.T
    lam = np.clip(nc @ light["dir"], 0, None)
    sky = 0.5 * (1 - nc[:, 1])                   # normals facing up (camera -y) get sky light
    shade = light["amb"] + light["diff"] * lam + light["sky"] * sky
    return alb * shade[:, None] * light["col"]


def sample_view(rng: np.random.Generator):
    # like photographs of birds: side views are the most common, but every azimuth occurs
    if rng.random() < 0.55:
        az = float((rng.choice([90.0, 270.0]) + rng.normal(0.0, 35.0)) % 360.0)
    else:
        az = rng.uniform(0.0, 360.0)
    el = float(np.clip(rng.normal(8.0, 15.0), -20.0, 45.0))
    roll = float(np.clip(rng.normal(0.0, 4.0), -10.0, 10.0))
    return az, el, roll


def sample_image_size(rng: np.random.Generator, size: int) -> tuple[int, int]:
    """(W, H): the longer side is ``size``; aspect 0.6..1, landscape more often."""
    short = int(round(size * rng.uniform(0.6, 1.0)))
    short = max(8, min(short, size))
    return (size, short) if rng.random() < 0.7 else (short, size)


def draw_bird_perch(rng, bg, bird, rot, scale, trans, bw, bh) -> None:
    """Sometimes (birds with folded wings, 60%) a branch under the feet, drawn into ``bg``."""
    if bird.shape.wing_spread < 0.5 and rng.random() < 0.6:
        vpart = np.zeros(len(bird.verts), np.int64)
        vpart[bird.faces] = bird.face_part[:, None]
        feet = bird.verts[np.isin(vpart, (B.LTOES, B.RTOES))]
        foot_px = scale * (feet.mean(0) @ rot.T)[:2] + trans
        foot_px[1] = scale * (feet @ rot.T)[:, 1].max() + trans[1]
        b = np.deg2rad(rng.uniform(-50, 50))
        A_, _, _ = B.canonical_transform()
        d3 = bird.posture @ A_ @ np.array([np.cos(b), np.sin(b), 0.0])   # horizontal in the design frame
        A.draw_perch(rng, bg, foot_px, (rot @ d3)[:2], rng.uniform(0.04, 0.08) * max(bw, bh))


def render(rng: np.random.Generator, size: int, category) -> Rendered:
    """Draw an instance of ``category`` (a :class:`~cmr_cli.synth.categories.SynthCategory`,
    e.g. ``categories.get("bird")``), a view and a background from ``rng`` and ray-cast
    the image."""
    cat = category
    shape = cat.shape.sample(rng)
    bird = cat.build(shape)
    pal = cat.palette(rng, shape)
    W, H = sample_image_size(rng, size)
    caster = _Caster(bird)
    frac = rng.uniform(*cat.fill)
    frame = cat.design_frame()[0]
    spec_k = len(cat.keypoints)
    for attempt in range(30):
        az, el, roll = cat.sample_view(rng)
        rot = view_rotation(az, el, roll, frame) @ bird.posture.T   # the camera absorbs the posture
        P = bird.verts @ rot.T
        lo, hi = P.min(0), P.max(0)
        ex, ey = hi[0] - lo[0], hi[1] - lo[1]
        scale = frac * min((W - 2) / ex, (H - 2) / ey)
        bw, bh = scale * ex, scale * ey
        x0 = rng.uniform(0.5, max(0.5, W - 1.5 - bw))
        y0 = rng.uniform(0.5, max(0.5, H - 1.5 - bh))
        truncated = rng.random() < cat.trunc_p
        if truncated:
            side = int(rng.integers(4))
            q = rng.uniform(*cat.trunc_q)
            if side == 0:
                x0 = -q * bw
            elif side == 1:
                x0 = W - 1 - (1 - q) * bw
            elif side == 2:
                y0 = -q * bh
            else:
                y0 = H - 1 - (1 - q) * bh
        trans = np.array([x0 - scale * lo[0], y0 - scale * lo[1]])
        kp_cam = bird.keypoints @ rot.T
        kp2 = scale * kp_cam[:, :2] + trans
        inside = (kp2[:, 0] >= 0) & (kp2[:, 0] <= W - 1) & (kp2[:, 1] >= 0) & (kp2[:, 1] <= H - 1)
        z0 = lo[2] - 1.0
        o, d = _rays(rot, scale, trans, kp2[:, 0], kp2[:, 1], z0)
        ray, _, loc = caster.cast(o, d)
        zhit = np.full(len(kp2), np.inf)
        zhit[ray] = loc @ rot[2]
        visible = inside & (zhit >= kp_cam[:, 2] - VIS_EPS)
        if visible.sum() >= min(cat.min_visible, spec_k):
            break
    # --- primary rays over the projected box (1 px margin), clipped to the image
    ix0, ix1 = max(0, int(np.floor(x0)) - 1), min(W - 1, int(np.ceil(x0 + bw)) + 1)
    iy0, iy1 = max(0, int(np.floor(y0)) - 1), min(H - 1, int(np.ceil(y0 + bh)) + 1)
    gy, gx = np.mgrid[iy0:iy1 + 1, ix0:ix1 + 1]
    px, py = gx.ravel().astype(np.float64), gy.ravel().astype(np.float64)
    o, d = _rays(rot, scale, trans, px, py, z0)
    ray, face, loc = caster.cast(o, d)
    light = {"dir": _unit(np.array([rng.uniform(-0.7, 0.7), rng.uniform(-1.0, -0.3), -rng.uniform(0.4, 1.0)])),
             "amb": rng.uniform(0.28, 0.42), "diff": rng.uniform(0.55, 0.75), "sky": rng.uniform(0.05, 0.15),
             "col": _unit(np.array([1.0, 1.0, 1.0]) + rng.normal(0, 0.04, 3)) * np.sqrt(3)}
    mask = np.zeros((H, W), np.uint8)
    part = np.full((H, W), -1, np.int16)
    colour = np.zeros((H, W, 3), np.float32)
    hx, hy = px[ray].astype(np.int64), py[ray].astype(np.int64)
    mask[hy, hx] = 1
    part[hy, hx] = bird.face_part[face]
    colour[hy, hx] = _shade(caster, bird, pal, light, rot, face, loc, cat.albedo)

    bg = cat.background(rng, H, W)
    if cat.decorate is not None:
        cat.decorate(rng, bg, bird, rot, scale, trans, bw, bh)

    # --- anti-aliasing: 4 extra samples at silhouette and part boundaries
    edge = np.zeros((H, W), bool)
    p = part.astype(np.int32)
    dh = p[:, 1:] != p[:, :-1]
    dv = p[1:, :] != p[:-1, :]
    edge[:, 1:] |= dh
    edge[:, :-1] |= dh
    edge[1:, :] |= dv
    edge[:-1, :] |= dv
    ey_, ex_ = np.nonzero(edge)
    img = np.where(mask[..., None] > 0, colour, bg)
    if len(ex_):
        offs = np.array([[-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25]])
        sx = (ex_[:, None] + offs[None, :, 0]).ravel()
        sy = (ey_[:, None] + offs[None, :, 1]).ravel()
        o, d = _rays(rot, scale, trans, sx, sy, z0)
        r2, f2, l2 = caster.cast(o, d)
        samp = np.repeat(bg[ey_, ex_], 4, axis=0).astype(np.float64)
        if len(r2):
            samp[r2] = _shade(caster, bird, pal, light, rot, f2, l2, cat.albedo)
        samp = samp.reshape(-1, 4, 3)
        img[ey_, ex_] = (samp.sum(1) + img[ey_, ex_]) / 5.0
    img = img + rng.normal(0, 0.012, img.shape).astype(np.float32)   # sensor grain
    image = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)

    ys, xs = np.nonzero(mask)
    bbox = np.array([xs.min() + 1, ys.min() + 1, xs.max() + 1, ys.max() + 1], dtype=np.float64)
    sigma = NOISE_FRAC * max(bbox[2] - bbox[0] + 1, bbox[3] - bbox[1] + 1)
    noisy = kp2 + rng.normal(0, sigma, kp2.shape)
    noisy[:, 0] = np.clip(noisy[:, 0], 0, W - 1)
    noisy[:, 1] = np.clip(noisy[:, 1], 0, H - 1)
    parts = np.zeros((3, len(kp2)))
    parts[0, visible] = noisy[visible, 0] + 1
    parts[1, visible] = noisy[visible, 1] + 1
    parts[2, visible] = 1
    return Rendered(image, mask, bbox, parts, rot, float(scale), trans, kp2, visible, az, el, roll,
                    bool(truncated), bird)


def _unit(v):
    return v / np.linalg.norm(v)
