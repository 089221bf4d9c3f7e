"""Appearance of the synthetic birds and their backgrounds.

Per instance a :class:`Palette` is drawn (back, belly, breast, head, cap, throat, wing,
bar, tail, beak, leg colours and which patterns are on: streaks on the back, spots on the
belly, wing bars, an eye stripe, an eye ring, a throat patch, a tail band). The albedo of a
surface point is a function of its part, its local coordinates on that part's unit shape
(see :mod:`cmr_cli.synth.bird`) and its canonical position, so patterns are painted on the
3D bird, symmetric about x = 0, and stay put when the view changes.

Backgrounds are a tilted two-colour gradient, low- and mid-frequency colour noise,
blurred shapes (out-of-focus foliage, sky, stones), sometimes a perch, and fine grain.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

from . import bird as B

# Reference colours (sRGB in [0, 1]) and how often each is drawn for the upper parts.
_COLOURS = {
    "brown": (0.45, 0.32, 0.20), "tan": (0.62, 0.50, 0.34), "dark_brown": (0.28, 0.19, 0.12),
    "rufous": (0.62, 0.30, 0.15), "gray": (0.50, 0.50, 0.52), "dark_gray": (0.27, 0.28, 0.30),
    "pale_gray": (0.74, 0.74, 0.74), "black": (0.07, 0.07, 0.08), "white": (0.94, 0.93, 0.90),
    "cream": (0.90, 0.84, 0.68), "yellow": (0.95, 0.80, 0.18), "orange": (0.92, 0.50, 0.14),
    "red": (0.76, 0.12, 0.10), "blue": (0.18, 0.38, 0.78), "sky_blue": (0.38, 0.62, 0.86),
    "olive": (0.45, 0.48, 0.24), "green": (0.18, 0.48, 0.30),
}
_UPPER = {"brown": 5, "tan": 2, "dark_brown": 2, "rufous": 1, "gray": 3, "dark_gray": 2,
          "black": 2, "olive": 2, "blue": 1, "sky_blue": 0.6, "green": 0.6, "red": 0.6, "yellow": 0.6}
_PALE = {"white": 3, "cream": 3, "pale_gray": 2, "tan": 1}
_BRIGHT = {"yellow": 2, "orange": 1.5, "red": 1, "rufous": 1.5, "white": 1}
_BEAK = {"black": 3, "dark_gray": 2, "yellow": 1.2, "orange": 1.2, "pale_gray": 0.8, "tan": 0.8}
_LEGS = {"dark_gray": 3, "black": 2, "tan": 1.5, "orange": 0.8, "pale_gray": 1}


def _pick(rng: np.random.Generator, table: dict) -> str:
    names = list(table)
    p = np.array([table[k] for k in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _jitter(rng: np.random.Generator, rgb, dh=0.025, ds=0.15, dv=0.15) -> np.ndarray:
    h, s, v = colorsys.rgb_to_hsv(*rgb)
    h = (h + rng.uniform(-dh, dh)) % 1.0
    s = float(np.clip(s * rng.uniform(1 - ds, 1 + ds), 0, 1))
    v = float(np.clip(v * rng.uniform(1 - dv, 1 + dv), 0, 1))
    return np.array(colorsys.hsv_to_rgb(h, s, v))


def _col(rng, table_or_name, **kw) -> np.ndarray:
    name = table_or_name if isinstance(table_or_name, str) else _pick(rng, table_or_name)
    return _jitter(rng, _COLOURS[name], **kw)


def _scale_v(rgb, k) -> np.ndarray:
    return np.clip(np.asarray(rgb) * k, 0, 1)


@dataclass
class Palette:
    back: np.ndarray
    belly: np.ndarray
    breast: np.ndarray
    head: np.ndarray
    cap: np.ndarray
    throat: np.ndarray
    wing: np.ndarray
    primaries: np.ndarray
    bar: np.ndarray
    tail: np.ndarray
    beak: np.ndarray
    leg: np.ndarray
    eye_ring: np.ndarray
    stripe: np.ndarray
    has_cap: bool
    has_streaks: bool
    has_spots: bool
    has_bars: bool
    has_stripe: bool
    has_ring: bool
    has_tail_band: bool
    spot_freq: float
    streak_freq: float
    noise_freq: np.ndarray   # (3, 3)
    noise_phase: np.ndarray  # (3,)

    @staticmethod
    def sample(rng: np.random.Generator) -> "Palette":
        back = _col(rng, _UPPER)
        r = rng.random()
        if r < 0.5:
            belly = _col(rng, _PALE, dv=0.06)
        elif r < 0.75:
            belly = _col(rng, _BRIGHT)
        else:
            belly = np.clip(back * 0.55 + 0.45 * rng.uniform(0.55, 0.95), 0, 1)
        breast = belly if rng.random() < 0.8 else _col(rng, _BRIGHT)
        r = rng.random()
        head = back if r < 0.5 else (_col(rng, "black") if r < 0.65 else _col(rng, _UPPER))
        cap = _col(rng, {"black": 2, "red": 1, "rufous": 1, "gray": 1, "yellow": 0.7, "blue": 0.5, "white": 0.5})
        throat = (_col(rng, {"black": 2, "white": 2, "yellow": 1, "red": 1}) if rng.random() < 0.3
                  else belly if rng.random() < 0.65 else head)
        wing = (_scale_v(back, rng.uniform(0.6, 0.95)) if rng.random() < 0.7
                else _col(rng, {"black": 2, "dark_gray": 2, "gray": 1, "blue": 1, "brown": 1}))
        primaries = _scale_v(wing, rng.uniform(0.45, 0.85))
        bar = _col(rng, {"white": 3, "cream": 1, "yellow": 0.5, "pale_gray": 1}, dv=0.05)
        tail = wing if rng.random() < 0.7 else _scale_v(back, rng.uniform(0.5, 0.8))
        stripe = _col(rng, {"black": 3, "white": 1.5, "dark_brown": 1})
        return Palette(
            back=back, belly=belly, breast=breast, head=head, cap=cap, throat=throat, wing=wing,
            primaries=primaries, bar=bar, tail=tail, beak=_col(rng, _BEAK), leg=_col(rng, _LEGS),
            eye_ring=_col(rng, {"white": 3, "cream": 1, "yellow": 0.5}, dv=0.05), stripe=stripe,
            has_cap=rng.random() < 0.3, has_streaks=rng.random() < 0.35, has_spots=rng.random() < 0.25,
            has_bars=rng.random() < 0.4, has_stripe=rng.random() < 0.3, has_ring=rng.random() < 0.3,
            has_tail_band=rng.random() < 0.2, spot_freq=float(rng.uniform(22, 40)),
            streak_freq=float(rng.uniform(10, 18)), noise_freq=rng.normal(0, 4.0, (3, 3)),
            noise_phase=rng.uniform(0, 2 * np.pi, 3))


def _smooth(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _mix(a, b, t):
    t = np.asarray(t)[..., None]
    return a * (1 - t) + b * t


def albedo(pal: Palette, bird: "B.Bird", part: np.ndarray, local: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """RGB albedo ``(N, 3)`` in [0, 1] of surface points.

    Args:
        part: ``(N,)`` part ids; local: ``(N, 3)`` local part coordinates (interpolated);
        pts: ``(N, 3)`` canonical positions.
    """
    n = len(part)
    out = np.zeros((n, 3))
    lx, ly, lz = local[:, 0], local[:, 1], local[:, 2]
    ax = np.abs(pts[:, 0])
    sym = np.stack([ax, pts[:, 1], pts[:, 2]], axis=1)
    noise = np.sin(sym @ pal.noise_freq.T + pal.noise_phase).sum(1) / 3.0        # low freq
    fine = np.sin(70 * pts[:, 1] + 9 * np.sin(45 * ax + 3 * pts[:, 2])) * np.sin(55 * pts[:, 2])

    m = part == B.BODY
    if m.any():
        z = lz[m] + 0.08 * noise[m]
        t_back = _smooth(-0.35, 0.2, z)
        below = _mix(pal.breast, pal.belly, _smooth(-0.5, 0.3, ly[m]))
        c = _mix(below, pal.back, t_back)
        if pal.has_streaks:
            th = np.arctan2(np.abs(lx[m]), lz[m])
            st = np.sin(pal.streak_freq * th + 2.0 * np.sin(6 * ly[m])) > 0.55
            c = np.where((st & (t_back > 0.5))[:, None], _scale_v(c, 0.55), c)
        if pal.has_spots:
            p = sym[m] * pal.spot_freq
            sp = np.sin(p[:, 0]) * np.sin(p[:, 1] + 1.3) * np.sin(p[:, 2] + 0.7)
            c = np.where(((sp > 0.45) & (t_back < 0.45) & (ly[m] < 0.5))[:, None],
                         _scale_v(pal.back, 0.5), c)
        out[m] = c

    m = part == B.NECK
    if m.any():   # local y: body -> head, local z: towards the front
        upper = _mix(pal.back, pal.head, _smooth(-0.4, 0.5, ly[m]))
        front = _mix(pal.breast, pal.throat, _smooth(-0.3, 0.6, ly[m]))
        out[m] = _mix(upper, front, _smooth(-0.2, 0.35, lz[m] + 0.05 * noise[m]))

    m = part == B.HEAD
    if m.any():   # local y: backwards, z: up
        c = np.broadcast_to(pal.head, (m.sum(), 3)).copy()
        c = _mix(pal.throat, c, _smooth(-0.6, -0.15, lz[m] - 0.25 * ly[m]))
        if pal.has_cap:
            c = _mix(c, pal.cap, _smooth(0.42, 0.55, lz[m] - 0.1 * ly[m]))
        if pal.has_stripe:
            band = (np.abs(lz[m] - 0.2) < 0.11) & (ly[m] > -0.75) & (np.abs(lx[m]) > 0.35)
            c = np.where(band[:, None], pal.stripe, c)
        eyes = bird.keypoints[[B.KEYPOINTS.index("LEye"), B.KEYPOINTS.index("REye")]]
        d = np.min(np.linalg.norm(pts[m][:, None, :] - eyes[None], axis=-1), axis=1) / bird.eye_radius
        if pal.has_ring:
            c = np.where((d < 1.45)[:, None], pal.eye_ring, c)
        c = np.where((d < 1.0)[:, None], np.array([0.05, 0.04, 0.03]), c)
        c = np.where((d < 0.3)[:, None], np.array([0.55, 0.55, 0.55]), c)   # catch light
        out[m] = c

    m = part == B.BEAK
    if m.any():
        out[m] = _mix(pal.beak, _scale_v(pal.beak, 0.6), _smooth(-0.2, 1.0, ly[m]))

    m = (part == B.LWING) | (part == B.RWING)
    if m.any():   # local y: shoulder (-1) -> tip (+1)
        y = ly[m]
        c = _mix(pal.wing, pal.primaries, _smooth(0.05, 0.45, y))
        edge = np.sin(26 * y + 3.5 * np.sin(8 * lx[m])) > 0.7
        c = np.where(edge[:, None], _scale_v(c, 1.3) * 0.85 + 0.1, c)
        if pal.has_bars:
            bar = ((y > -0.42) & (y < -0.32)) | ((y > -0.18) & (y < -0.08))
            c = np.where(bar[:, None], pal.bar, c)
        out[m] = c

    m = part == B.TAIL
    if m.any():
        c = _mix(pal.tail, _scale_v(pal.tail, 0.7), _smooth(-0.5, 1.0, ly[m]))
        c = np.where((np.sin(40 * lx[m]) > 0.8)[:, None], _scale_v(c, 0.8), c)
        if pal.has_tail_band:
            c = np.where((ly[m] > 0.72)[:, None], pal.bar, c)
        out[m] = c

    m = np.isin(part, (B.LLEG, B.RLEG, B.LTOES, B.RTOES))
    if m.any():
        out[m] = pal.leg

    out *= (1.0 + 0.07 * noise + 0.05 * fine)[:, None]
    return np.clip(out, 0.0, 1.0)


# ---------------------------------------------------------------- backgrounds

_SCENES = {
    "sky": [((0.45, 0.65, 0.90), (0.80, 0.88, 0.95))],
    "foliage": [((0.20, 0.35, 0.15), (0.40, 0.55, 0.25)), ((0.30, 0.42, 0.20), (0.15, 0.25, 0.12))],
    "ground": [((0.55, 0.50, 0.40), (0.40, 0.33, 0.25)), ((0.65, 0.60, 0.50), (0.45, 0.40, 0.32))],
    "water": [((0.35, 0.50, 0.60), (0.20, 0.32, 0.42))],
    "dusk": [((0.75, 0.60, 0.45), (0.45, 0.45, 0.55))],
    "gray": [((0.62, 0.63, 0.62), (0.42, 0.43, 0.42))],
}
_SCENE_P = {"sky": 2, "foliage": 3, "ground": 1.5, "water": 1, "dusk": 0.6, "gray": 1}
_SHAPE_COLS = {
    "sky": [(0.9, 0.93, 0.97), (0.55, 0.7, 0.9), (0.3, 0.45, 0.2)],
    "foliage": [(0.1, 0.22, 0.08), (0.45, 0.6, 0.25), (0.6, 0.7, 0.35), (0.35, 0.28, 0.18)],
    "ground": [(0.3, 0.24, 0.17), (0.7, 0.65, 0.55), (0.35, 0.45, 0.2)],
    "water": [(0.6, 0.75, 0.8), (0.15, 0.25, 0.3), (0.3, 0.45, 0.3)],
    "dusk": [(0.9, 0.7, 0.5), (0.3, 0.3, 0.4), (0.2, 0.25, 0.15)],
    "gray": [(0.8, 0.8, 0.8), (0.3, 0.3, 0.3), (0.4, 0.5, 0.3)],
}


def _noise_field(rng, h, w, cells, channels=3):
    import cv2

    g = rng.normal(0, 1, (cells[0] + 2, cells[1] + 2, channels)).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC).reshape(h, w, channels)


def background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A non-flat background ``(h, w, 3)`` float32 in [0, 1]."""
    import cv2

    scene = _pick(rng, _SCENE_P)
    c1, c2 = _SCENES[scene][int(rng.integers(len(_SCENES[scene])))]
    c1 = _jitter(rng, c1, dh=0.03, ds=0.2, dv=0.15)
    c2 = _jitter(rng, c2, dh=0.03, ds=0.2, dv=0.15)
    # everything but the grain is blurred, so it is drawn at a reduced resolution
    s = max(h, w)
    f = 4 if s >= 512 else 2
    hs, ws = -(-h // f), -(-w // f)
    ang = rng.uniform(-0.5, 0.5)
    yy, xx = np.mgrid[0:hs, 0:ws].astype(np.float32)
    t = ((yy / max(hs - 1, 1) - 0.5) * np.cos(ang) + (xx / max(ws - 1, 1) - 0.5) * np.sin(ang)) + 0.5
    t = np.clip(t, 0, 1)[..., None]
    layer = (np.asarray(c1, np.float32) * (1 - t) + np.asarray(c2, np.float32) * t).astype(np.float32)
    ss = max(hs, ws)
    cols = _SHAPE_COLS[scene]
    for _ in range(int(rng.integers(4, 16))):   # blurred blobs: leaves, sky, stones
        col = _jitter(rng, cols[int(rng.integers(len(cols)))], dh=0.04, ds=0.25, dv=0.25)
        cx, cy = rng.uniform(-0.1, 1.1) * ws, rng.uniform(-0.1, 1.1) * hs
        ax1, ax2 = rng.uniform(0.04, 0.35) * ss, rng.uniform(0.04, 0.35) * ss
        alpha = rng.uniform(0.3, 0.9)
        m = np.zeros((hs, ws), np.uint8)
        cv2.ellipse(m, (int(cx), int(cy)), (max(1, int(ax1)), max(1, int(ax2))), float(rng.uniform(0, 180)),
                    0, 360, 255, -1, lineType=cv2.LINE_AA)
        a = (m.astype(np.float32) * (alpha / 255.0))[..., None]
        layer += a * (np.asarray(col, np.float32) - layer)
    if rng.random() < 0.5:   # out-of-focus twigs
        for _ in range(int(rng.integers(1, 4))):
            col = _jitter(rng, (0.3, 0.22, 0.15), dv=0.3)
            p0 = (int(rng.uniform(0, ws)), int(rng.uniform(0, hs)))
            p1 = (int(rng.uniform(0, ws)), int(rng.uniform(0, hs)))
            cv2.line(layer, p0, p1, tuple(float(x) for x in col), max(1, int(rng.uniform(0.01, 0.04) * ss)),
                     lineType=cv2.LINE_AA)
    sigma = rng.uniform(0.015, 0.05) * ss
    layer = cv2.GaussianBlur(layer, (0, 0), sigma)
    img = cv2.resize(layer, (w, h), interpolation=cv2.INTER_LINEAR)
    img = img * (1 + 0.12 * _noise_field(rng, h, w, (int(rng.integers(2, 6)), int(rng.integers(2, 6))), 1))
    mid = _noise_field(rng, h, w, (int(rng.integers(8, 20)), int(rng.integers(8, 20))), 1)
    img = img * (1 + 0.06 * mid) + 0.01 * _noise_field(rng, h, w, (6, 6))
    return np.clip(img, 0, 1).astype(np.float32)


def draw_perch(rng: np.random.Generator, img: np.ndarray, foot_px: np.ndarray, direction: np.ndarray,
               thickness: float) -> None:
    """Draw a branch through ``foot_px`` along image ``direction`` into ``img`` (in place)."""
    import cv2

    h, w = img.shape[:2]
    d = np.asarray(direction, dtype=np.float64)
    nd = np.linalg.norm(d)
    d = np.array([1.0, 0.0]) if nd < 1e-6 else d / nd
    ang = np.arctan2(d[1], d[0])                      # branches look best roughly level
    ang = (ang + np.pi / 2) % np.pi - np.pi / 2
    ang = float(np.clip(ang, -np.deg2rad(35), np.deg2rad(35)))
    d = np.array([np.cos(ang), np.sin(ang)])
    L = 1.5 * (h + w)
    normal = np.array([-d[1], d[0]])
    if normal[1] > 0:
        normal = -normal            # points up in the image
    centre = np.asarray(foot_px, dtype=np.float64) - normal * thickness * 0.35
    col = _jitter(rng, (0.38, 0.28, 0.18), dv=0.3, ds=0.3)
    th = max(2, int(round(thickness)))
    p0 = centre - d * L
    p1 = centre + d * L
    sh = 4    # sub-pixel bits; more overflows OpenCV's fixed-point clipping
    pt = lambda p: (int(round(p[0] * (1 << sh))), int(round(p[1] * (1 << sh))))  # noqa: E731
    cv2.line(img, pt(p0), pt(p1), tuple(float(x) for x in col * 0.7), th, cv2.LINE_AA, sh)
    hi = centre + normal * thickness * 0.18
    cv2.line(img, pt(hi - d * L), pt(hi + d * L), tuple(float(x) for x in np.clip(col * 1.1, 0, 1)),
             max(1, int(th * 0.45)), cv2.LINE_AA, sh)
