"""A real viewer opens the toolkit's GLBs: three.js's GLTFLoader in headless Chromium.

The mesh is the deformed icosphere of test_export.py with a spherical texture of two
strongly coloured halves -- red on the object's left (canonical ``x > 0``), blue on its
right -- baked into an xatlas atlas by :func:`bake_atlas` and written by :func:`glb_bytes`.
three.js renders it from the glTF front (+Z, the head) on black; with the documented frame
(:func:`canonical_to_gltf`: canonical +X is glTF +X, the viewer's right) and correct UVs
(glTF's v flip) the screenshot shows the object blue on the left and red on the right.
An untextured or mis-mapped load cannot pass: white base colour renders grey, wrong UVs
mix the colours across the atlas charts. A GLB whose PNG is corrupted loads without its
texture (three.js warns) and must fail the same check; a truncated GLB fails to load.

The screenshots are kept in ``$CMR_TEST_ARTIFACTS`` (default ``test-artifacts/`` at the
repository root) as ``viewer.png`` and ``viewer-broken-texture.png``.

Skips, saying why, when chromium or ``node_modules/three`` is missing -- unless
``CMR_REQUIRE_VIEWER=1`` (CI), which makes that an error.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cmr_cli.export import bake_atlas, glb_bytes
from cmr_cli.mesh import symmetric_icosphere

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "viewer"))
from test_export import deformed_verts  # noqa: E402
from viewer import ROOT, render_glb, viewer_missing  # noqa: E402

if viewer_missing() is not None and os.environ.get("CMR_REQUIRE_VIEWER") == "1":
    raise RuntimeError(f"CMR_REQUIRE_VIEWER=1 but {viewer_missing()}")
pytestmark = pytest.mark.skipif(viewer_missing() is not None, reason=str(viewer_missing()))

RED = np.array([0.9, 0.08, 0.08])
BLUE = np.array([0.08, 0.1, 0.9])
ATLAS = 256


def artifacts_dir() -> Path:
    d = Path(os.environ.get("CMR_TEST_ARTIFACTS") or ROOT / "test-artifacts")
    d.mkdir(parents=True, exist_ok=True)
    return d


def halves_uv_image(H: int = 64, W: int = 128) -> np.ndarray:
    """(3, H, W) spherical UV image: red where the sphere direction has ``x > 0``
    (``u`` in the middle half of the width, see :func:`cmr_cli.mesh.sphere_uv`), blue
    elsewhere."""
    u = 2 * (np.arange(W) + 0.5) / W - 1  # column centre -> u in [-1, 1]
    left = np.abs(u) < 0.5               # atan2(y, x) in (-pi/2, pi/2): x > 0
    img = np.empty((3, H, W), np.float32)
    img[:, :, left] = RED[:, None, None]
    img[:, :, ~left] = BLUE[:, None, None]
    return img


@pytest.fixture(scope="module")
def glb() -> bytes:
    sm = symmetric_icosphere(3)
    v = deformed_verts()
    tm = bake_atlas(v, sm.faces, sm.face_uvs, halves_uv_image(), ATLAS, keypoints=v[[0, 5]],
                    keypoint_names=["Beak", "Tail"], name="halves")
    return glb_bytes(tm)


def pixel_classes(img: np.ndarray) -> dict:
    """Masks over an ``(H, W, 3)`` screenshot: ``object`` (not the black background),
    ``red`` / ``blue`` (that channel at least twice each other one), ``grey`` (channels
    within 25 of each other, as an untextured white material renders)."""
    x = img.astype(np.int32)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    obj = x.max(axis=2) > 40
    return {"object": obj,
            "red": obj & (r > 2 * g) & (r > 2 * b),
            "blue": obj & (b > 2 * r) & (b > 2 * g),
            "grey": obj & (x.max(axis=2) - x.min(axis=2) < 25)}


def texture_failures(res) -> list[str]:
    """Why a viewer result does not show the halves texture (empty when it does)."""
    if not res.ok:
        return [f"did not load: {res.error}"]
    out = []
    tex = res.textured_meshes()
    if len(tex) != 1 or not tex[0]["hasUV"] or (tex[0]["map"]["width"], tex[0]["map"]["height"]) != (ATLAS, ATLAS):
        out.append(f"expected one mesh with UVs and a {ATLAS}x{ATLAS} texture map, got {res.meshes}")
    c = pixel_classes(res.image)
    n = int(c["object"].sum())
    if n < 0.15 * c["object"].size:
        return out + [f"the object covers only {n} pixels"]
    frac = {k: float(c[k].sum()) / n for k in ("red", "blue", "grey")}
    if frac["red"] < 0.3 or frac["blue"] < 0.3 or frac["red"] + frac["blue"] < 0.95:
        out.append(f"object pixels are not the texture's red and blue: {frac}")
    # Where: the object's left part on screen is blue, its right part red.
    cols = np.flatnonzero(c["object"].any(axis=0))
    x0, x1 = cols[0], cols[-1] + 1
    w = x1 - x0
    left, right = slice(x0, x0 + int(0.4 * w)), slice(x1 - int(0.4 * w), x1)
    for side, sl, want in (("left", left, "blue"), ("right", right, "red")):
        o = c["object"][:, sl].sum()
        share = c[want][:, sl].sum() / max(o, 1)
        if share < 0.95:
            out.append(f"the {side} of the object is {100 * share:.0f}% {want}, expected nearly all")
    return out


@pytest.fixture
def save(capsys):
    """``save(image, name)``: keep a screenshot in the artefacts folder and say where (on
    the terminal, past pytest's capture)."""

    def _save(img: np.ndarray, name: str, seconds: float | None = None) -> Path:
        p = artifacts_dir() / name
        Image.fromarray(img).save(p)
        with capsys.disabled():
            took = "" if seconds is None else f" (loaded and rendered in {seconds:.1f} s)"
            print(f"\nviewer screenshot: {p}{took}")
        return p

    return _save


def test_textured_glb_shows_its_texture_in_threejs(glb, save):
    res = render_glb(glb)
    assert res.image is not None, res
    save(res.image, "viewer.png", res.seconds)
    assert res.ok, res.error
    assert texture_failures(res) == [], (texture_failures(res), res.logs)
    assert {"halves", "keypoints", "Beak", "Tail"} <= set(res.nodes)
    assert not [m for m in res.logs if "GLTFLoader" in m], res.logs


def test_a_broken_texture_does_not_pass(glb, save):
    data = bytearray(glb)
    at = data.find(b"\x89PNG\r\n\x1a\n")
    assert at > 0
    data[at:at + 64] = bytes(64)  # signature and IHDR gone: the image cannot be decoded
    res = render_glb(bytes(data))
    assert res.ok, res.error  # three.js loads the mesh anyway ...
    if res.image is not None:
        save(res.image, "viewer-broken-texture.png")
    assert res.textured_meshes() == []  # ... without its texture,
    assert any("texture" in m.lower() for m in res.logs), res.logs  # says so,
    fails = texture_failures(res)
    assert fails, "a GLB with a broken texture passed the texture check"
    c = pixel_classes(res.image)  # and the pixels alone tell: grey, no texture colours
    assert c["grey"].sum() > 0.95 * c["object"].sum() > 0
    assert c["red"].sum() == c["blue"].sum() == 0


def test_a_truncated_glb_fails_to_load(glb):
    res = render_glb(glb[: len(glb) // 2])
    assert not res.ok and res.error
    assert texture_failures(res) and "did not load" in texture_failures(res)[0]


def test_cmr_export_mean_shape_opens_with_named_keypoints(tmp_path, save):
    from cmr_cli.cli import main
    from cmr_cli.data import load_category
    from test_export_cmd import make_net, save_net

    ckpt = save_net(make_net(), tmp_path / "model.pt")
    out = tmp_path / "mean.glb"
    assert main(["export", str(ckpt), "--mean-shape", "-o", str(out)]) == 0
    res = render_glb(out.read_bytes())
    assert res.ok, res.error
    save(res.image, "viewer-mean-shape.png")
    names = list(load_category("cub").keypoints)
    assert set(names) <= set(res.nodes)
    shape = next(m for m in res.meshes if m["mesh"] == "mean_shape")
    assert shape["vertices"] == 162 and shape["map"] is None
    # The white body renders grey, the red keypoint markers red.
    c = pixel_classes(res.image)
    assert c["grey"].sum() > 0.5 * c["object"].sum() > 0 and c["red"].sum() > 20
