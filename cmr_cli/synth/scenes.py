"""Views, backgrounds, ground shadows and README texts of the aeroplane and car collections.

Views follow PASCAL3D+: the azimuth is uniform over the full circle; the elevation is
mostly between -10 and 40 degrees (aeroplanes are also seen from below, in flight); a few
degrees of roll. Backgrounds: aeroplanes in the sky (gradient, clouds) or over an airfield
(horizon, tarmac or grass, a distant tree line, runway markings); cars in streets (buildings
with windows, trees, sky over asphalt with lane markings) or on open ground, with a soft
shadow under the car.
"""

from __future__ import annotations

import numpy as np

from .appearance import _jitter, _noise_field

TRUNC_P = 0.15
AERO_ELEVATION = (-40.0, 50.0)
AERO_ROLL = 15.0
CAR_ELEVATION = (-10.0, 45.0)
CAR_ROLL = 8.0
AERO_MIN_VISIBLE, CAR_MIN_VISIBLE = 4, 5     # views with fewer visible keypoints are drawn again


def aeroplane_view(rng: np.random.Generator) -> tuple[float, float, float]:
    """Azimuth U(0, 360); elevation N(10, 12) with p 0.85 (on the ground, level flight) else
    N(-15, 8) (overhead), clipped to :data:`AERO_ELEVATION`; roll N(0, 5) clipped to +-15."""
    az = float(rng.uniform(0.0, 360.0))
    if rng.random() < 0.85:
        el = rng.normal(10.0, 12.0)
    else:
        el = rng.normal(-15.0, 8.0)
    el = float(np.clip(el, *AERO_ELEVATION))
    roll = float(np.clip(rng.normal(0.0, 5.0), -AERO_ROLL, AERO_ROLL))
    return az, el, roll


def car_view(rng: np.random.Generator) -> tuple[float, float, float]:
    """Azimuth U(0, 360); elevation N(12, 10) clipped to :data:`CAR_ELEVATION`; roll N(0, 3)
    clipped to +-8."""
    az = float(rng.uniform(0.0, 360.0))
    el = float(np.clip(rng.normal(12.0, 10.0), *CAR_ELEVATION))
    roll = float(np.clip(rng.normal(0.0, 3.0), -CAR_ROLL, CAR_ROLL))
    return az, el, roll


# ------------------------------------------------------------------ backgrounds

def _low_res(h, w):
    f = 4 if max(h, w) >= 512 else 2
    return -(-h // f), -(-w // f)


def _finish(rng, layer, h, w, blur):
    import cv2

    ss = max(layer.shape[:2])
    layer = cv2.GaussianBlur(layer, (0, 0), blur * ss)
    img = cv2.resize(layer, (w, h), interpolation=cv2.INTER_LINEAR)
    img = img * (1 + 0.08 * _noise_field(rng, h, w, (int(rng.integers(2, 6)), int(rng.integers(2, 6))), 1))
    img = img * (1 + 0.05 * _noise_field(rng, h, w, (int(rng.integers(8, 20)), int(rng.integers(8, 20))), 1))
    img = img + 0.01 * _noise_field(rng, h, w, (6, 6))
    return np.clip(img, 0, 1).astype(np.float32)


def _gradient(hs, ws, top, bottom, y0=0.0, y1=1.0):
    t = np.clip((np.linspace(0, 1, hs, dtype=np.float32) - y0) / max(y1 - y0, 1e-3), 0, 1)[:, None, None]
    row = np.asarray(top, np.float32) * (1 - t) + np.asarray(bottom, np.float32) * t
    return np.broadcast_to(row, (hs, ws, 3)).copy()


def _clouds(rng, layer, n):
    import cv2

    hs, ws = layer.shape[:2]
    for _ in range(n):
        col = _jitter(rng, (0.95, 0.95, 0.96), dv=0.06, ds=0.3)
        cx, cy = rng.uniform(-0.1, 1.1) * ws, rng.uniform(-0.1, 0.9) * hs
        for _ in range(int(rng.integers(2, 6))):   # a cloud is a cluster of puffs
            m = np.zeros((hs, ws), np.uint8)
            a1, a2 = rng.uniform(0.05, 0.2) * ws, rng.uniform(0.03, 0.09) * hs
            cv2.ellipse(m, (int(cx + rng.normal(0, a1)), int(cy + rng.normal(0, a2))), (max(1, int(a1)), max(1, int(a2))),
                        0.0, 0, 360, 255, -1, lineType=cv2.LINE_AA)
            a = (m.astype(np.float32) * (rng.uniform(0.4, 0.9) / 255.0))[..., None]
            layer += a * (np.asarray(col, np.float32) - layer)


def _ground(rng, hs, ws, horizon, far, near):
    """Rows below ``horizon`` (fraction) blend from ``far`` to ``near``."""
    g = _gradient(hs, ws, far, near, horizon, 1.0)
    return g, int(round(horizon * hs))


def aeroplane_background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Sky (p 0.5: gradient and clouds) or an airfield under a sky; ``(h, w, 3)`` float32."""
    import cv2

    hs, ws = _low_res(h, w)
    top = _jitter(rng, (0.3, 0.5, 0.85), dh=0.03, ds=0.25, dv=0.15)
    low = _jitter(rng, (0.72, 0.82, 0.93), dh=0.03, ds=0.25, dv=0.1)
    if rng.random() < 0.15:    # overcast
        top, low = _jitter(rng, (0.62, 0.64, 0.68), dv=0.1), _jitter(rng, (0.8, 0.81, 0.83), dv=0.08)
    layer = _gradient(hs, ws, top, low)
    if rng.random() < 0.5:
        _clouds(rng, layer, int(rng.integers(1, 8)))
        return _finish(rng, layer, h, w, rng.uniform(0.004, 0.02))
    hz = rng.uniform(0.3, 0.75)
    _clouds(rng, layer, int(rng.integers(0, 4)))
    grass = rng.random() < 0.5
    far = _jitter(rng, (0.42, 0.5, 0.32) if grass else (0.55, 0.55, 0.55), dv=0.15)
    near = _jitter(rng, (0.3, 0.42, 0.2) if grass else (0.42, 0.42, 0.43), dv=0.15)
    g, row = _ground(rng, hs, ws, hz, far, near)
    layer[row:] = g[row:]
    # a tarmac strip with markings, a distant tree line or buildings
    if grass and rng.random() < 0.6:
        y0 = int(row + rng.uniform(0.1, 0.5) * (hs - row))
        th = max(1, int(rng.uniform(0.05, 0.2) * (hs - row)))
        cv2.rectangle(layer, (0, y0), (ws, y0 + th), tuple(float(x) for x in _jitter(rng, (0.45, 0.45, 0.46))), -1)
    if rng.random() < 0.6:
        y = int(row + rng.uniform(0.2, 0.7) * (hs - row))
        for x in range(int(rng.uniform(0, 20)), ws, int(rng.integers(14, 30))):
            cv2.line(layer, (x, y), (x + int(rng.integers(5, 12)), y), (0.92, 0.92, 0.9), 1, cv2.LINE_AA)
    band = max(1, int(rng.uniform(0.01, 0.05) * hs))
    col = _jitter(rng, (0.2, 0.28, 0.18) if rng.random() < 0.6 else (0.55, 0.55, 0.58), dv=0.2)
    for x in range(0, ws, 3):
        hh = int(band * rng.uniform(0.4, 1.4))
        cv2.line(layer, (x, row), (x, max(0, row - hh)), tuple(float(v) for v in col), 3)
    return _finish(rng, layer, h, w, rng.uniform(0.003, 0.012))


def car_background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A street (buildings or trees over asphalt) or open ground; ``(h, w, 3)`` float32."""
    import cv2

    hs, ws = _low_res(h, w)
    layer = _gradient(hs, ws, _jitter(rng, (0.45, 0.62, 0.85), ds=0.3, dv=0.15),
                      _jitter(rng, (0.78, 0.84, 0.9), dv=0.1))
    hz = rng.uniform(0.25, 0.6)
    row = int(round(hz * hs))
    r = rng.random()
    if r < 0.55:      # buildings
        x = int(-rng.uniform(0, 20))
        while x < ws:
            bw = int(rng.uniform(0.15, 0.5) * ws)
            top = int(row - rng.uniform(0.2, 1.2) * row)
            col = _jitter(rng, [(0.7, 0.65, 0.58), (0.55, 0.5, 0.45), (0.75, 0.75, 0.75), (0.5, 0.35, 0.3),
                                (0.85, 0.82, 0.75)][int(rng.integers(5))], dv=0.15)
            cv2.rectangle(layer, (x, top), (x + bw, row), tuple(float(v) for v in col), -1)
            win = tuple(float(v) for v in _jitter(rng, (0.2, 0.25, 0.32), dv=0.3))
            step = max(4, int(rng.uniform(0.03, 0.07) * ws))
            for yy in range(top + step // 2, row - step // 2, step):
                for xx in range(x + step // 2, x + bw - step // 2, step):
                    cv2.rectangle(layer, (xx, yy), (xx + step // 2, yy + step // 2), win, -1)
            x += bw
    elif r < 0.85:    # trees
        for _ in range(int(rng.integers(6, 20))):
            col = _jitter(rng, (0.2, 0.35, 0.15), dv=0.3, ds=0.2)
            cx, cy = int(rng.uniform(0, ws)), int(row - rng.uniform(0.0, 0.8) * row)
            ax = int(rng.uniform(0.05, 0.2) * ws)
            cv2.ellipse(layer, (cx, cy), (ax, int(ax * rng.uniform(0.8, 1.5))), 0.0, 0, 360,
                        tuple(float(v) for v in col), -1, lineType=cv2.LINE_AA)
    asphalt = rng.random() < 0.75
    far = _jitter(rng, (0.45, 0.45, 0.46) if asphalt else (0.45, 0.5, 0.3), dv=0.2)
    near = _jitter(rng, (0.33, 0.33, 0.34) if asphalt else (0.35, 0.42, 0.22), dv=0.2)
    g, row = _ground(rng, hs, ws, hz, far, near)
    layer[row:] = g[row:]
    if asphalt:
        cv2.rectangle(layer, (0, row), (ws, row + max(1, int(0.03 * hs))), (0.6, 0.6, 0.6), -1)   # kerb
        if rng.random() < 0.7:
            y = int(row + rng.uniform(0.3, 0.8) * (hs - row))
            x = int(rng.uniform(0, 15))
            col = (0.9, 0.9, 0.88) if rng.random() < 0.7 else (0.9, 0.78, 0.2)
            while x < ws:
                cv2.line(layer, (x, y), (x + int(rng.integers(8, 20)), y), col, max(1, int(0.01 * hs)), cv2.LINE_AA)
                x += int(rng.integers(20, 40))
    return _finish(rng, layer, h, w, rng.uniform(0.004, 0.015))


def car_shadow(rng, bg, inst, rot, scale, trans, bw, bh) -> None:
    """Darken a blurred footprint under the car (its ground-plane bounding box), in place."""
    import cv2

    from . import car as CA

    A, c, k = CA.canonical_transform()
    design = (((inst.verts @ inst.posture) + c) / k) @ A
    lo, hi = design.min(0), design.max(0)
    m = 0.02
    corners = np.array([[lo[0] - m, lo[1] + m, 0.0], [hi[0] + m, lo[1] + m, 0.0], [hi[0] + m, hi[1] - m, 0.0],
                        [lo[0] - m, hi[1] - m, 0.0]])
    canon = (k * (corners @ A.T) - c) @ inst.posture.T
    px = scale * (canon @ rot.T)[:, :2] + trans
    h, w = bg.shape[:2]
    mask = np.zeros((h, w), np.float32)
    sh = 4
    cv2.fillPoly(mask, [np.round(px * (1 << sh)).astype(np.int32)], 1.0, cv2.LINE_AA, sh)
    sigma = max(1.0, 0.04 * max(bw, bh))
    mask = cv2.GaussianBlur(mask, (0, 0), sigma)
    bg *= (1.0 - rng.uniform(0.35, 0.6) * mask)[..., None]


# ------------------------------------------------------------------ README texts

def aeroplane_readme(n_train, n_test, size, seed, fmt, truncated, mean_vis) -> str:
    return _readme("aeroplane", n_train, n_test, size, seed, fmt, truncated, mean_vis, """\
procedurally built aeroplanes (airliners with two or four engines, fighter jets, business
jets with rear engines and T-tails, light propeller planes, twin turboprops, gliders and
biplanes; fuselage, wings, tail, engines, propeller and landing gear vary per aeroplane),
with liveries (body, belly, cheat line, tail colours and logos, windows, camouflage on
military types), Lambertian shading under a random light, over skies with clouds or
airfields. Viewpoints cover all azimuths, elevations mostly -10..40 degrees (some from
below) and a few degrees of roll""", 8)


def car_readme(n_train, n_test, size, seed, fmt, truncated, mean_vis) -> str:
    return _readme("car", n_train, n_test, size, seed, fmt, truncated, mean_vis, """\
procedurally built cars (sedans, hatchbacks, SUVs, vans, pickups and sports cars; length,
width, heights, bonnet, boot, windscreen and rear-window slopes, roof taper, wheel base,
wheel size and ground clearance vary per car), with paint, glass, rims, lights and trim,
Lambertian shading under a random light and a shadow on the ground, over streets and open
ground. Viewpoints cover all azimuths, elevations mostly 0..35 degrees and a few degrees
of roll""", 12)


def _readme(name, n_train, n_test, size, seed, fmt, truncated, mean_vis, what, k) -> str:
    return f"""Synthetic {name} collection written by `cmr synth --category {name}` (seed {seed}).

{n_train} training and {n_test} test images of {what}; the objects fill 35-95% of the
image and {truncated} are cut by the border. Images are non-square; the longer side is
{size} pixels. The images and masks are ray cast (embree, or trimesh's intersector without
it; orthographic rays), independent of the toolkit's differentiable renderer. Average
visible keypoints per image: {mean_vis:.1f} of {k}.

Layout (the release's CUB layout, with the PASCAL3D+ {name} keypoints):
  images/train/NNNNN.{fmt}, images/test/NNNNN.{fmt}
  train.mat, test.mat   struct array `images`: rel_path (relative to images/), bbox.x1 y1 x2 y2
                        (1-indexed, inclusive: the mask's extent), parts (3 x {k}: 1-indexed x,
                        y, visibility; invisible = 0 0 0; a pixel or two of annotation noise),
                        mask (H x W, 0/1), width, height, id, class_id (1), train, test
  category.json         the built-in `{name}` category spec ({k} keypoints, in file order)
  gt/                   ground truth: true cameras, 3D keypoints, meshes (see gt/README.txt)
  preview.png           16 images with mask outlines and keypoints

Use it as any collection: `cmr sfm train.mat` (it reads the category.json here; `--category`
overrides), `cmr init-meanshape`, `cmr train`.
"""


_FRAMES = {
    "aeroplane": ("right_wing->left_wing and right_elevator->left_elevator point along +X",
                  "noselanding->tail", "+Z = X x Y is up (the top of the fuselage)",
                  "azimuth 0 faces the nose, 90 the aeroplane's right side, 180 its tail, 270 its left side; "
                  "elevation > 0 looks down on its top",
                  "azimuth U(0, 360); elevation N(10, 12) (p 0.85) or N(-15, 8) (p 0.15, seen from below), "
                  "clipped to -40..50; roll N(0, 5) clipped to +-15"),
    "car": ("right_front_wheel->left_front_wheel and right_back_wheel->left_back_wheel point along +X",
            "left_front_wheel->left_back_wheel (and the right side's)", "+Z = X x Y is up (the roof)",
            "azimuth 0 faces the front of the car, 90 its right side, 180 its back, 270 its left side; "
            "elevation > 0 looks down on its roof",
            "azimuth U(0, 360); elevation N(12, 10) clipped to -10..45; roll N(0, 3) clipped to +-8"),
}


def gt_readme(name: str, min_visible: int) -> str:
    from . import aeroplane as AE
    from . import car as CA

    import textwrap

    x, y, z, view, dist = _FRAMES[name]
    mod = AE if name == "aeroplane" else CA
    k = len(mod.KEYPOINTS)
    wrap = lambda t: textwrap.fill(" ".join(t.split()), 90)  # noqa: E731
    frame = wrap(f"""Canonical frame (the category spec's axes, the SfM frame): {x}; +Y along {y};
{z}. Every mesh is symmetric about x = 0. The template (mean) {name} has {y}
exactly along +Y, its keypoint centroid at the origin and largest pairwise keypoint
distance 2. Each instance is built upright in a design frame and mapped to the canonical
frame by the template's similarity; then it is turned about X so that its keypoints best
match the template's (least squares after centring; its `posture`), so `rot` is the camera
of the category's mean shape.""")
    views = wrap(f"""Viewpoint distribution (PASCAL3D+-like): {dist}. The object's extent is 35-95% of the
image's (uniform); {int(TRUNC_P * 100)}% of the images cut the object by the border (8-35% of
its extent outside); views with fewer than {min_visible} visible keypoints are
drawn again.""")
    view = textwrap.fill(view, 90, initial_indent=" " * 28, subsequent_indent=" " * 28).lstrip()
    return f"""Ground truth of this synthetic {name} collection.

{frame}

Camera (SfM file convention, pixels of the original image): a canonical 3D point X lands at
    x_pix0 = scale * (rot @ X)[:2] + trans
where x_pix0 = parts[:2] - 1 are 0-indexed pixel coordinates (x right, y down; pixel
centres at integers). The camera looks along +z of rot @ X (smaller z is nearer); rays are
orthographic (weak perspective). `rot` is exactly the rotation used to render.

{views}

<split>.npz (split = train | test; N images, in the order of <split>.mat):
  rot (N,3,3) float64, scale (N,) float64, trans (N,2) float64     the true camera
  keypoints3d (N,{k},3)      canonical 3D keypoints of each instance, on its surface
  mean_keypoints3d ({k},3)   keypoints of the template
  visible (N,{k}) bool       visibility used in the .mat (depth test + image bounds)
  keypoints2d (N,{k},2)      exact 0-indexed projections (before annotation noise)
  rel_path (N,)             image paths, as in the .mat
  azimuth, elevation, roll (N,) degrees, the view in the upright design frame:
                            {view}
  truncated (N,) bool       the object was placed partly outside the image
  posture (N,3,3)           the rotation about X into each instance's canonical frame:
                            rot = view_rotation(azimuth, elevation, roll) @ posture.T
  shape_params (N,P), shape_param_names (P,)   the shape parameters (`kind` indexes
                            {', '.join(mod.KINDS)})
  keypoint_names ({k},)      the category spec's keypoint order

meshes_<split>.npz (all instances share one topology: every part is there, the parts an
instance lacks are shrunk to a speck inside it):
  verts (N,V,3) float32     canonical vertices of each instance's mesh (the rendered mesh)
  faces (F,3) int32         0-based triangles, outward winding; each part is a closed
                            (watertight) surface, the mesh is their union
  face_part (F,) uint8, part_names (P,)   the part of each face
  mean_verts (V,3) float32  the template

mean_mesh.ply               the template as a PLY file.

Load a mesh:  m = np.load("gt/meshes_train.npz"); trimesh.Trimesh(m["verts"][i], m["faces"])
"""


def bird_readme(n_train, n_test, size, seed, fmt, truncated, mean_vis) -> str:
    return f"""Synthetic bird collection written by `cmr synth` (seed {seed}).

{n_train} training and {n_test} test images of procedurally built birds (body, neck, head,
beak, tail, two wings, two legs with toes; shape varies per bird: fat/thin body, head size,
beak and tail length, tail fan, posture, wings folded to spread), with per-bird colour
patterns (back, belly, breast, head, cap, throat, wings with bars, tail; streaks, spots,
eye stripes and rings), Lambertian shading under a random light, over non-flat
backgrounds (gradients, noise, blurred shapes, sometimes a perch). Viewpoints cover all
azimuths, elevations -20..45 degrees and a few degrees of roll; birds fill 30-90% of the
image and {truncated} are cut by the border. Images are non-square; the longer side is {size}
pixels. The images and masks are ray cast (embree, or trimesh's intersector without it;
orthographic rays), independent of the toolkit's differentiable renderer. Average visible
keypoints per image: {mean_vis:.1f}.

Layout (the release's CUB layout):
  images/train/NNNNN.{fmt}, images/test/NNNNN.{fmt}
  train.mat, test.mat   struct array `images`: rel_path (relative to images/), bbox.x1 y1 x2 y2
                        (1-indexed, inclusive: the mask's extent), parts (3 x 15: 1-indexed x,
                        y, visibility; invisible = 0 0 0; a pixel or two of annotation noise),
                        mask (H x W, 0/1), width, height, id, class_id (1), train, test
  category.json         the `cub` category spec (15 CUB keypoints)
  gt/                   ground truth: true cameras, 3D keypoints, meshes (see gt/README.txt)
  preview.png           16 images with mask outlines and keypoints

The .mat files and images/ follow the release's CUB layout, so anything that reads CUB
reads this collection unchanged; gt/ is what CUB does not have: the 3D truth.
"""


BIRD_GT_README = """Ground truth of this synthetic collection.

Canonical frame (the release's): +X from the bird's right to its left (RLeg->LLeg and
RWing->LWing point along +X), +Y from crown towards tail, +Z = X x Y dorsal. Every mesh is
symmetric about x = 0. The template (mean) bird has Crown->Tail exactly along +Y, its
keypoint centroid at the origin and largest pairwise keypoint distance 2. Each bird's
frame is turned about X so that its keypoints best match the template's (least squares
after centring): a bird that holds its body more upright is the mean bird seen by a
camera tilted the other way, so `rot` is the camera of the category's mean shape.

Camera (SfM file convention, pixels of the original image): a canonical 3D point X lands at
    x_pix0 = scale * (rot @ X)[:2] + trans
where x_pix0 = parts[:2] - 1 are 0-indexed pixel coordinates (x right, y down; pixel
centres at integers). The camera looks along +z of rot @ X (smaller z is nearer); rays are
orthographic (weak perspective). `rot` is exactly the rotation used to render.

<split>.npz (split = train | test; N images, in the order of <split>.mat):
  rot (N,3,3) float64, scale (N,) float64, trans (N,2) float64     the true camera
  keypoints3d (N,15,3)      canonical 3D keypoints of each instance, on its surface
  mean_keypoints3d (15,3)   keypoints of the template (mean) bird
  visible (N,15) bool       visibility used in the .mat (depth test + image bounds)
  keypoints2d (N,15,2)      exact 0-indexed projections (before annotation noise)
  rel_path (N,)             image paths, as in the .mat
  azimuth, elevation, roll (N,) degrees, the view in the bird's upright design frame:
                            azimuth 0 faces the bird, 90 its right side, 180 its back,
                            270 its left side; elevation > 0 looks down on its back
  truncated (N,) bool       the bird was placed partly outside the image
  posture (N,3,3)           the rotation about X that turned each bird into its canonical
                            frame: rot = view_rotation(azimuth, elevation, roll) @ posture.T
  shape_params (N,P), shape_param_names (P,)   the shape parameters of each bird
  keypoint_names (15,)      CUB keypoint order

meshes_<split>.npz (all birds share one topology):
  verts (N,V,3) float32     canonical vertices of each instance's mesh (the rendered mesh)
  faces (F,3) int32         0-based triangles, outward winding
  face_part (F,) uint8, part_names (P,)   the part of each face
  mean_verts (V,3) float32  the template bird

mean_mesh.ply               the template bird as a PLY file.

Load a mesh:  m = np.load("gt/meshes_train.npz"); trimesh.Trimesh(m["verts"][i], m["faces"])
"""
