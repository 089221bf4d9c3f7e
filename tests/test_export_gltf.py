"""GLB export: Khronos glTF validator (0 errors, 0 warnings), trimesh round trip,
structure (material, frame, keypoint nodes).

The validator is the npm package ``gltf-validator`` (``npm ci`` at the repo root installs
the pinned version from package-lock.json); these tests skip, saying why, only when node
or the package is missing -- unless ``CMR_REQUIRE_GLTF_VALIDATOR=1`` (CI), which makes
that an error.
"""

from __future__ import annotations

import json
import os
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from cmr_cli.export import TexturedMesh, bake_atlas, canonical_to_gltf, compute_atlas, export_mesh, glb_bytes
from cmr_cli.mesh import symmetric_icosphere

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gltf_validate import summary, validate, validator_missing  # noqa: E402
from test_export import checker_image, deformed_verts  # noqa: E402

# CI sets CMR_REQUIRE_GLTF_VALIDATOR=1 so a missing validator fails instead of skipping.
if validator_missing() is not None and os.environ.get("CMR_REQUIRE_GLTF_VALIDATOR") == "1":
    raise RuntimeError(f"CMR_REQUIRE_GLTF_VALIDATOR=1 but {validator_missing()}")
needs_validator = pytest.mark.skipif(validator_missing() is not None, reason=str(validator_missing()))


@pytest.fixture(scope="module")
def meshes():
    sm = symmetric_icosphere(3)
    v = deformed_verts()
    atlas = compute_atlas(v, sm.faces, 512)
    kp = v[[0, 5, 40]]
    names = ["Beak", "Tail", "Back"]
    tm = bake_atlas(v, sm.faces, sm.face_uvs, checker_image(), 512, atlas=atlas, keypoints=kp, keypoint_names=names)
    plain = TexturedMesh(v, sm.faces, name="mean_shape", keypoints=kp, keypoint_names=names)
    colored = TexturedMesh(v, sm.faces, vertex_colors=np.tile([[200, 30, 10]], (len(v), 1)).astype(np.uint8))
    return {"textured": tm, "plain": plain, "colored": colored, "verts": v}


def read_glb(path) -> tuple[dict, bytes]:
    data = Path(path).read_bytes()
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert (magic, version, length) == (b"glTF", 2, len(data))
    jlen, jtype = struct.unpack_from("<I4s", data, 12)
    assert jtype == b"JSON" and jlen % 4 == 0
    doc = json.loads(data[20:20 + jlen])
    blen, btype = struct.unpack_from("<I4s", data, 20 + jlen)
    assert btype == b"BIN\0" and blen % 4 == 0
    return doc, data[28 + jlen:28 + jlen + blen]


@needs_validator
def test_glb_passes_the_khronos_validator(tmp_path, meshes):
    paths = [tmp_path / "textured.glb", tmp_path / "markers.glb", tmp_path / "plain.glb", tmp_path / "colored.glb",
             tmp_path / "canonical.glb"]
    export_mesh(meshes["textured"], paths[0])
    export_mesh(meshes["textured"], paths[1], markers=True)
    export_mesh(meshes["plain"], paths[2], markers=True, marker_radius=0.05)
    export_mesh(meshes["colored"], paths[3])
    export_mesh(meshes["textured"], paths[4], frame="canonical")
    reports = validate(*paths)
    for rep in reports:
        print(summary(rep))
        issues = rep["issues"]
        assert issues["numErrors"] == 0, summary(rep)
        assert issues["numWarnings"] == 0, summary(rep)
        # Only infos allowed: keypoint nodes without a marker mesh are empty nodes.
        assert {m["code"] for m in issues["messages"]} <= {"NODE_EMPTY"}, summary(rep)
    info = reports[0]["info"]
    assert info["totalVertexCount"] == meshes["textured"].num_verts
    assert info["totalTriangleCount"] == 1280 and info["materialCount"] == 1
    assert info["resources"][-1]["image"]["width"] == 512 and info["resources"][-1]["mimeType"] == "image/png"


def test_glb_round_trip_in_trimesh(tmp_path, meshes):
    import trimesh

    tm = meshes["textured"]
    export_mesh(tm, tmp_path / "bird.glb")
    scene = trimesh.load(tmp_path / "bird.glb")
    (geom,) = scene.geometry.values()
    assert geom.vertices.shape == (tm.num_verts, 3) and geom.faces.shape == (tm.num_faces, 3)
    assert np.array_equal(geom.faces, tm.faces)
    assert np.allclose(geom.vertices, canonical_to_gltf(tm.verts), atol=1e-5)
    assert np.allclose(geom.visual.uv, tm.uv, atol=1e-6)  # trimesh undoes glTF's v flip
    mat = geom.visual.material
    assert np.array_equal(np.asarray(mat.baseColorTexture.convert("RGB")), tm.texture)
    assert mat.metallicFactor == 0 and mat.roughnessFactor == 1
    # Outward faces: normals from the winding agree with the stored vertex normals.
    fn = geom.face_normals
    vn = canonical_to_gltf(tm.vertex_normals())[tm.faces].mean(axis=1)
    assert (np.einsum("ij,ij->i", fn, vn) > 0).all()
    # Keypoint nodes with their names and translations (glTF frame).
    for name, p in zip(tm.keypoint_names, canonical_to_gltf(tm.keypoints)):
        T, _ = scene.graph.get(name)
        assert np.allclose(T[:3, 3], p, atol=1e-6)


def test_glb_structure_material_and_frame(tmp_path, meshes):
    tm = meshes["textured"]
    export_mesh(tm, tmp_path / "bird.glb")
    doc, binary = read_glb(tmp_path / "bird.glb")
    (mat,) = doc["materials"]
    pbr = mat["pbrMetallicRoughness"]
    assert pbr["baseColorFactor"] == [1.0, 1.0, 1.0, 1.0]
    assert pbr["metallicFactor"] == 0.0 and pbr["roughnessFactor"] == 1.0
    assert pbr["baseColorTexture"]["index"] == 0 and mat["doubleSided"] is False
    prim = doc["meshes"][0]["primitives"][0]
    assert set(prim["attributes"]) == {"POSITION", "NORMAL", "TEXCOORD_0"} and prim["mode"] == 4
    assert doc["images"][0]["mimeType"] == "image/png"
    view = doc["bufferViews"][doc["images"][0]["bufferView"]]
    assert binary[view["byteOffset"]:view["byteOffset"] + 8] == b"\x89PNG\r\n\x1a\n"
    # Upright and facing +Z: the head (canonical -Y end) is the +Z end, the back up.
    acc = doc["accessors"][prim["attributes"]["POSITION"]]
    pv = doc["bufferViews"][acc["bufferView"]]
    pos = np.frombuffer(binary, np.float32, acc["count"] * 3, pv["byteOffset"]).reshape(-1, 3)
    v = tm.verts
    head, dorsal = np.argmin(v[:, 1]), np.argmax(v[:, 2])
    assert np.argmax(pos[:, 2]) == head and np.argmax(pos[:, 1]) == dorsal
    assert acc["min"] == pos.min(axis=0).tolist() and acc["max"] == pos.max(axis=0).tolist()
    names = [n.get("name") for n in doc["nodes"]]
    assert "keypoints" in names and {"Beak", "Tail", "Back"} <= set(names)
    # Writing the same mesh twice gives the same bytes.
    assert glb_bytes(tm) == glb_bytes(tm)


def test_untextured_glb_has_a_plain_material(tmp_path, meshes):
    export_mesh(meshes["plain"], tmp_path / "mean.glb", markers=True)
    doc, _ = read_glb(tmp_path / "mean.glb")
    assert "images" not in doc and "textures" not in doc
    assert "baseColorTexture" not in doc["materials"][0]["pbrMetallicRoughness"]
    assert doc["materials"][1]["name"] == "keypoint_marker" and len(doc["meshes"]) == 2
    kp_nodes = [n for n in doc["nodes"] if n.get("name") in {"Beak", "Tail", "Back"}]
    assert len(kp_nodes) == 3 and all(n["mesh"] == 1 for n in kp_nodes)


@needs_validator
def test_awkward_shapes_still_export_valid_glbs(tmp_path):
    """Predicted shapes can be noisy, partly collapsed, flat, tiny or huge."""
    sm = symmetric_icosphere(3)
    rng = np.random.default_rng(0)
    img = checker_image()
    cases = {"noisy": sm.verts + rng.normal(0, 0.15, sm.verts.shape), "flat": sm.verts * [1, 1, 0],
             "tiny": sm.verts * 1e-4, "huge": sm.verts * 1e3}
    collapsed = sm.verts.copy()
    collapsed[:50] = 0.0
    cases["collapsed"] = collapsed
    paths = []
    for name, v in cases.items():
        tm = bake_atlas(v, sm.faces, sm.face_uvs, img, 256)
        assert tm.texture.min() > 0  # filled, no black background
        paths += export_mesh(tm, tmp_path / f"{name}.glb")
    for rep in validate(*paths):
        assert rep["issues"]["numErrors"] == 0 and rep["issues"]["numWarnings"] == 0, summary(rep)
