"""First-hit ray casting against a triangle mesh: embree (via ``embreex``) when it is
installed, trimesh's pure-Python intersector otherwise.

Embree reports only which triangle each ray hits first; the hit point is then found in
float64 by intersecting the ray with that triangle's plane, so locations do not carry
embree's float32 rounding.
"""

from __future__ import annotations

import numpy as np

try:  # pragma: no cover - depends on the platform
    from embreex import rtcore_scene as _rts
    from embreex.mesh_construction import TriangleMesh as _EmbreeTriangles
    HAVE_EMBREE = True
except Exception:  # pragma: no cover
    HAVE_EMBREE = False


class RayCaster:
    """Cast many rays against one mesh (``verts (V, 3)``, ``faces (F, 3)``)."""

    def __init__(self, verts: np.ndarray, faces: np.ndarray, use_embree: bool | None = None):
        self.verts = np.asarray(verts, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        tri = self.verts[self.faces]
        self._a = tri[:, 0]
        self._n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.embree = HAVE_EMBREE if use_embree is None else (use_embree and HAVE_EMBREE)
        if self.embree:
            self._origin = self.verts.min(axis=0)
            self._scene = _rts.EmbreeScene()
            _EmbreeTriangles(scene=self._scene, vertices=(self.verts - self._origin).astype(np.float32),
                             indices=self.faces.astype(np.int32))
        else:
            import trimesh
            from trimesh.ray.ray_triangle import RayMeshIntersector

            self._tm = RayMeshIntersector(trimesh.Trimesh(self.verts, self.faces, process=False))

    def with_verts(self, verts: np.ndarray) -> "RayCaster":
        """The same acceleration structure, but hit points computed on ``verts`` (a slightly
        different copy of the mesh, e.g. before float32 rounding)."""
        import copy

        other = copy.copy(self)
        other.verts = np.asarray(verts, dtype=np.float64)
        tri = other.verts[self.faces]
        other._a = tri[:, 0]
        other._n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        if not self.embree:
            import trimesh
            from trimesh.ray.ray_triangle import RayMeshIntersector

            other._tm = RayMeshIntersector(trimesh.Trimesh(other.verts, self.faces, process=False))
        return other

    def first_hits(self, origins: np.ndarray, dirs: np.ndarray):
        """``(ray_index, face_index, location)`` of the rays that hit, nearest hit each."""
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        if len(origins) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
        if self.embree:
            prim = self._scene.run((origins - self._origin).astype(np.float32), dirs.astype(np.float32))
            prim = np.asarray(prim, dtype=np.int64)
            ray = np.nonzero(prim >= 0)[0]
            face = prim[ray]
            o, d, n = origins[ray], dirs[ray], self._n[face]
            den = (d * n).sum(1)
            den = np.where(np.abs(den) < 1e-300, 1e-300, den)
            t = ((self._a[face] - o) * n).sum(1) / den
            return ray, face, o + t[:, None] * d
        face, ray, loc = self._tm.intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
        order = np.argsort(ray, kind="stable")
        return (np.asarray(ray, np.int64)[order], np.asarray(face, np.int64)[order],
                np.asarray(loc, np.float64).reshape(-1, 3)[order])
