"""Preview images of a keypoint shape and of a mean mesh (PIL only, orthographic views).

Views use the SfM camera convention (``cam = R @ X``; screen x right, y down; larger
``cam_z`` is further). In the canonical frame (+X object's left, +Y crown -> tail for birds,
+Z dorsal) the standard views are:

- *side*: seen from the object's left (+X), head on the left of the picture, back up;
- *top*: seen from above (+Z), head on the left, the object's left side at the bottom;
- *front*: facing the head (from -Y), the object's left on the picture's right;
- *3/4*: the side view turned 35 degrees towards the front and 25 degrees from above.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..rotation import axis_rotation_np

__all__ = ["VIEWS", "draw_keypoint_shape", "draw_mesh", "HullGap", "hull_gaps", "gap_note"]

VIEWS = {
    "side (from +X)": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]]),
    "top (from +Z)": np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]),
    "front (from -Y)": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
}


def _three_quarter():
    return axis_rotation_np("x", np.deg2rad(-25)) @ axis_rotation_np("y", np.deg2rad(35)) @ VIEWS["side (from +X)"]


_PALETTE = [(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180),
            (70, 200, 200), (240, 50, 230), (150, 150, 0), (0, 128, 128), (170, 110, 40),
            (128, 0, 0), (0, 0, 128), (128, 128, 128), (255, 180, 0), (100, 60, 200)]


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # very old Pillow
        return ImageFont.load_default()


def _extent(points: np.ndarray, rots, pad: float) -> float:
    """The largest 2D extent of ``points`` over the views, padded (one scale for all)."""
    if len(points) < 2:
        return 1.0
    return max(float(np.ptp(points @ R[:2].T, axis=0).max()) for R in rots) * pad


def _panel_transform(points2d: np.ndarray, size: int, margin: int, extent: float):
    c = 0.5 * (points2d.min(0) + points2d.max(0)) if len(points2d) else np.zeros(2)
    k = (size - 2 * margin) / max(extent, 1e-9)
    return lambda p: (p - c) * k + size / 2.0


def draw_keypoint_shape(S: np.ndarray, names: list[str] | tuple[str, ...], hull_faces: np.ndarray | None = None,
                        title: str = "", panel: int = 360):
    """Three views of a keypoint shape ``S (K, 3)`` with labelled keypoints and its hull.

    Args:
        hull_faces: ``(H, 3)`` 0-based triangles drawn as edges (e.g. the convex hull).
    Returns:
        a ``PIL.Image`` (RGB).
    """
    from PIL import Image, ImageDraw

    S = np.asarray(S, dtype=np.float64)
    views = list(VIEWS.items()) + [("3/4 view", _three_quarter())]
    head = 26
    img = Image.new("RGB", (panel * len(views), panel + head + (22 if title else 0)), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    f_small, f_big = _font(12), _font(15)
    y0 = 0
    if title:
        draw.text((8, 3), title, fill=(0, 0, 0), font=f_big)
        y0 = 22
    extent = _extent(S, [R for _, R in views], 1.12)
    edges = set()
    if hull_faces is not None:
        for a, b, c in np.asarray(hull_faces).reshape(-1, 3):
            for u, v in ((a, b), (b, c), (c, a)):
                edges.add((min(u, v), max(u, v)))
    for j, (label, R) in enumerate(views):
        ox = j * panel
        cam = S @ R.T
        tf = _panel_transform(cam[:, :2], panel, 30, extent)
        p = tf(cam[:, :2]) + np.array([ox, y0 + head])
        draw.rectangle([ox, y0, ox + panel - 1, y0 + panel + head - 1], outline=(200, 200, 200))
        draw.text((ox + 8, y0 + 5), label, fill=(40, 40, 40), font=f_big)
        for u, v in sorted(edges, key=lambda e: -(cam[e[0], 2] + cam[e[1], 2])):
            far = 0.5 * (cam[u, 2] + cam[v, 2]) > 0
            col = (205, 205, 215) if far else (120, 120, 150)
            draw.line([tuple(p[u]), tuple(p[v])], fill=col, width=1)
        mid = 0.5 * (cam[:, 2].min() + cam[:, 2].max())
        for k in np.argsort(-cam[:, 2]):  # far first; the far half faded
            col = _PALETTE[k % len(_PALETTE)]
            if cam[k, 2] > mid:
                col = tuple(int(0.55 * c + 0.45 * 255) for c in col)
            x, y = p[k]
            draw.ellipse([x - 4, y - 4, x + 4, y + 4], fill=col, outline=(0, 0, 0))
            draw.text((x + 6, y - 7), str(names[k]) if k < len(names) else str(k), fill=col, font=f_small)
        # axes glyph: where +X, +Y, +Z point in this view
        base = np.array([ox + 30.0, y0 + panel + head - 34.0])
        for axis, name, col in ((0, "X", (200, 0, 0)), (1, "Y", (0, 150, 0)), (2, "Z", (0, 0, 220))):
            d = R[:2, axis] * 18
            draw.line([tuple(base), tuple(base + d)], fill=col, width=2)
            draw.text(tuple(base + d * 1.25 - 4), name, fill=col, font=f_small)
    return img


class HullGap(NamedTuple):
    """A keypoint the initial mesh does not reach: index ``k``, the distance ``gap`` from
    it to the nearest vertex, that as a share of its distance from the origin
    (``relative``), and ``angle_deg``, how far the nearest vertex ray is from its direction."""

    k: int
    gap: float
    relative: float
    angle_deg: float


def hull_gaps(verts: np.ndarray, keypoints: np.ndarray, hull_faces: np.ndarray | None = None,
              min_relative: float = 0.15) -> list[HullGap]:
    """The keypoints on the hull (corners of ``hull_faces``; all without it) that lie
    more than ``min_relative`` of their distance from the origin away from every vertex of
    the mesh ``verts (V, 3)``, furthest first.

    The mean mesh moves each icosphere vertex along its ray onto the hull, so it reaches a
    hull corner only if some ray passes close to it; a long, thin tip of the hull (a bird's
    tail) subtends a smaller angle than the rays are apart, and the mesh stops short of it.
    That is the release's construction, not an error: the training's keypoint term moves
    the mesh out to the keypoint."""
    V = np.asarray(verts, np.float64)
    P = np.asarray(keypoints, np.float64)
    corners = range(len(P)) if hull_faces is None or len(hull_faces) == 0 else \
        sorted(set(np.asarray(hull_faces, np.int64).ravel().tolist()))
    u = V / np.maximum(np.linalg.norm(V, axis=1, keepdims=True), 1e-12)
    out = []
    for k in corners:
        r = float(np.linalg.norm(P[k]))
        gap = float(np.linalg.norm(V - P[k], axis=1).min())
        if r > 0 and gap > min_relative * r:
            ang = float(np.degrees(np.arccos(np.clip(u @ (P[k] / r), -1.0, 1.0)).min()))
            out.append(HullGap(int(k), gap, gap / r, ang))
    return sorted(out, key=lambda g: -g.relative)


def gap_note(gaps: list[HullGap], names, num_verts: int) -> str:
    """One line for the preview: which keypoints the mesh stops short of, and why."""
    if not gaps:
        return ""
    what = ", ".join(f"{names[g.k] if names is not None else g.k} by {g.gap:.2f} ({100 * g.relative:.0f}% of its "
                     f"radius; nearest ray {g.angle_deg:.1f} deg off)" for g in gaps[:3])
    return (f"The mesh stops short of {what}: the hull's tip there is narrower than the {num_verts} vertex rays "
            f"are apart (the release's construction; training's keypoint term pulls the mesh out; a finer icosphere "
            f"level (--subdivisions) comes closer).")


def draw_mesh(verts: np.ndarray, faces: np.ndarray, keypoints: np.ndarray | None = None,
              names: list[str] | tuple[str, ...] | None = None, title: str = "", panel: int = 360,
              color=(120, 160, 215), note: str = "", rings: tuple[int, ...] = ()):
    """Flat-shaded orthographic views of a mesh (outward ``faces``), keypoints on top.

    Back faces are culled and the rest painted far to near; the light comes from the
    viewer. ``note`` is written under the views (wrapped), and the keypoints ``rings`` get a
    red ring. Returns a ``PIL.Image`` (RGB).
    """
    import textwrap

    from PIL import Image, ImageDraw

    V = np.asarray(verts, dtype=np.float64)
    Fc = np.asarray(faces, dtype=np.int64)
    views = list(VIEWS.items()) + [("3/4 view", _three_quarter())]
    head = 26
    note_lines = textwrap.wrap(note, width=max(40, panel * len(views) // 8)) if note else []
    foot = 18 * len(note_lines) + (8 if note_lines else 0)
    img = Image.new("RGB", (panel * len(views), panel + head + (22 if title else 0) + foot), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    f_small, f_big = _font(12), _font(15)
    y0 = 0
    if title:
        draw.text((8, 3), title, fill=(0, 0, 0), font=f_big)
        y0 = 22
    for i, line in enumerate(note_lines):
        draw.text((8, y0 + panel + head + 4 + 18 * i), line, fill=(150, 20, 20), font=f_small)
    pts = V if keypoints is None else np.concatenate([V, np.asarray(keypoints, dtype=np.float64)])
    extent = _extent(pts, [R for _, R in views], 1.08)
    for j, (label, R) in enumerate(views):
        ox = j * panel
        cam = V @ R.T
        tf = _panel_transform(cam[:, :2], panel, 20, extent)
        p = tf(cam[:, :2]) + np.array([ox, y0 + head])
        draw.rectangle([ox, y0, ox + panel - 1, y0 + panel + head - 1], outline=(200, 200, 200))
        draw.text((ox + 8, y0 + 5), label, fill=(40, 40, 40), font=f_big)
        tri = cam[Fc]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        nn = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        front = nn[:, 2] < 0  # facing the viewer (camera looks along +z)
        order = np.flatnonzero(front)[np.argsort(-tri[front, :, 2].mean(1))]
        for fi in order:
            shade = 0.25 + 0.75 * float(-nn[fi, 2])
            col = tuple(int(c * shade) for c in color)
            draw.polygon([tuple(p[i]) for i in Fc[fi]], fill=col, outline=tuple(int(c * shade * 0.8) for c in color))
        if keypoints is not None:
            kc = np.asarray(keypoints, dtype=np.float64) @ R.T
            kp = tf(kc[:, :2]) + np.array([ox, y0 + head])
            # Keypoints behind the middle of the shape are drawn hollow and faded (the mesh
            # hides them); near ones solid, drawn last.
            mid = 0.5 * (cam[:, 2].min() + cam[:, 2].max())
            for k in np.argsort(-kc[:, 2]):
                col = _PALETTE[k % len(_PALETTE)]
                x, y = kp[k]
                behind = kc[k, 2] > mid
                if behind:
                    faded = tuple(int(0.45 * c + 0.55 * 255) for c in col)
                    draw.ellipse([x - 3, y - 3, x + 3, y + 3], outline=faded)
                else:
                    faded = col
                    draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=col, outline=(0, 0, 0))
                if names is not None:
                    draw.text((x + 5, y - 7), str(names[k]), fill=faded, font=f_small)
                if k in rings:
                    draw.ellipse([x - 8, y - 8, x + 8, y + 8], outline=(220, 0, 0), width=2)
    return img
