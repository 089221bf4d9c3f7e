"""The CMR network: ResNet-18 encoder, shape / camera / texture-flow heads, learned mean
shape and keypoint assignment (Kanazawa et al. 2018, section 3; the release's sizes).

Conventions:

- Input images ``(B, 3, S, S)`` float in [0, 1], RGB; the model normalises them with the
  ImageNet mean / std itself (the texture is sampled from the *unnormalised* image).
- Vertices are in the canonical object frame, symmetric about x = 0, in the order of
  :class:`cmr_cli.mesh.SymmetricMesh`: ``[independent | left (x > 0) | right]``; shape
  parameters (mean shape, deformation) exist for the ``num_free = num_indep + num_sym``
  free vertices only and :func:`cmr_cli.mesh.expand_free` mirrors them.
- A camera is ``(B, 7)`` ``[s, tx, ty, qw, qx, qy, qz]`` (see :mod:`cmr_cli.camera`).
- UV image ``(B, C, Huv, Wuv)``: ``u = atan2(y, x) / pi`` along the width and ``v`` along
  the height, both in [-1, 1] with ``align_corners=False`` texel centres (the spherical map
  of :mod:`cmr_cli.mesh`). Mirroring the object (x -> -x, phi -> pi - phi) acts on the UV
  image as the reflection ``u -> 1 - u (mod 2)``, which fixes the columns at
  ``u = +-1/2`` (the plane x = 0). The texture flow is predicted for the half
  ``u in [-1/2, 1/2]`` (the x > 0 side, where the free vertices are), ``Wuv / 2`` texels
  wide, and :func:`mirror_uv_half` fills the outer quarters by that reflection, so
  mirrored faces read the same texels as their twins.
- Texture flow ``(B, Huv, Wuv, 2)`` in [-1, 1]: for each texel, the ``(x, y)`` position
  in the input image (``grid_sample`` order and ``align_corners=False``) whose colour it
  copies.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Mapping, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import CmrError
from ..mesh import SymmetricMesh, expand_free
from .camera_head import CAMERA_HEADS, CameraHead, CameraHeadOutput, keypoint_camera
from .conv import Conv2d
from .resnet import IMAGENET_MEAN, IMAGENET_STD, ResNet18Trunk, is_meta_module, trunk_output_size

__all__ = ["MeshTopology", "ModelConfig", "ModelOutput", "Encoder", "ShapePredictor",
           "TextureFlowPredictor", "CMRNet", "mirror_uv_half", "apply_free_smoothing", "free_smoothing_operators",
           "check_free_smoothing_operators",
           "sample_texture_from_flow"]


# --------------------------------------------------------------------------- topology

@dataclass(frozen=True)
class MeshTopology:
    """The fixed mesh of a model: template vertices, faces, symmetry and UVs.

    The model's float32 copy of a :class:`cmr_cli.mesh.SymmetricMesh` (built with
    :meth:`from_symmetric_mesh`) plus its icosphere level; checkpoints store it with
    :meth:`to_dict` / :meth:`from_dict`.

    Attributes:
        verts: ``(V, 3)`` float32 vertices the mean shape starts from (the mean-shape npz).
        faces: ``(F, 3)`` int64 faces, outward winding.
        num_indep: vertices on the plane x = 0 (first in the order).
        num_sym: mirror pairs (left ones next, then their mirrors in the same order).
        face_uvs: ``(F, 3, 2)`` float32 per-corner UVs in [-1, 1] (``u`` may pass 1 on seam
            faces; sample with :func:`cmr_cli.mesh.sample_uv_texture`, which wraps).
        mirror: ``(V,)`` int64 index of each vertex's mirror.
        subdivisions: icosphere subdivision level of the topology.
    """

    verts: np.ndarray
    faces: np.ndarray
    num_indep: int
    num_sym: int
    face_uvs: np.ndarray
    mirror: np.ndarray
    subdivisions: int = 3

    def __post_init__(self):
        V = self.verts.shape[0]
        if self.verts.ndim != 2 or self.verts.shape[1] != 3:
            raise CmrError(f"mesh verts must be V x 3, got shape {self.verts.shape}")
        if self.num_indep + 2 * self.num_sym != V:
            raise CmrError(f"mesh has {V} vertices but num_indep + 2 * num_sym = "
                           f"{self.num_indep + 2 * self.num_sym}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or self.faces.min() < 0 or self.faces.max() >= V:
            raise CmrError("mesh faces must be F x 3 indices of its vertices")
        if self.face_uvs.shape != (self.faces.shape[0], 3, 2):
            raise CmrError(f"mesh face_uvs must be {(self.faces.shape[0], 3, 2)}, got {self.face_uvs.shape}")
        if self.mirror.shape != (V,):
            raise CmrError(f"mesh mirror must have {V} entries, got {self.mirror.shape}")

    @property
    def num_verts(self) -> int:
        return int(self.verts.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def num_free(self) -> int:
        return self.num_indep + self.num_sym

    @staticmethod
    def from_symmetric_mesh(mesh: SymmetricMesh, subdivisions: int | None = None) -> "MeshTopology":
        """The topology of ``mesh`` (the template; a mean-shape file holds one as
        :attr:`cmr_cli.sfm.meanshape.MeanShape.mesh`, with its ``subdivisions``).

        ``subdivisions`` None: the icosphere level of ``mesh``'s vertex count
        (``V = 10 * 4**level + 2``).
        """
        if not isinstance(mesh, SymmetricMesh):
            raise TypeError(f"expected a SymmetricMesh, got {type(mesh).__name__}")
        if subdivisions is None:
            V = mesh.num_verts
            subdivisions = int(round(math.log((V - 2) / 10, 4))) if V > 2 else 0
        return MeshTopology(
            verts=np.asarray(mesh.verts, dtype=np.float32).copy(),
            faces=np.asarray(mesh.faces, dtype=np.int64).copy(),
            num_indep=int(mesh.num_indep),
            num_sym=int(mesh.num_sym),
            face_uvs=np.asarray(mesh.face_uvs, dtype=np.float32).copy(),
            mirror=np.asarray(mesh.mirror, dtype=np.int64).copy(),
            subdivisions=int(subdivisions),
        )

    def to_dict(self) -> dict:
        """Plain tensors and ints (for checkpoints)."""
        return {"verts": torch.from_numpy(np.asarray(self.verts, np.float32)),
                "faces": torch.from_numpy(np.asarray(self.faces, np.int64)),
                "face_uvs": torch.from_numpy(np.asarray(self.face_uvs, np.float32)),
                "mirror": torch.from_numpy(np.asarray(self.mirror, np.int64)),
                "num_indep": int(self.num_indep), "num_sym": int(self.num_sym),
                "subdivisions": int(self.subdivisions)}

    @staticmethod
    def from_dict(d: Mapping) -> "MeshTopology":
        return MeshTopology(
            verts=np.asarray(d["verts"].numpy() if isinstance(d["verts"], Tensor) else d["verts"], np.float32),
            faces=np.asarray(d["faces"].numpy() if isinstance(d["faces"], Tensor) else d["faces"], np.int64),
            num_indep=int(d["num_indep"]), num_sym=int(d["num_sym"]),
            face_uvs=np.asarray(d["face_uvs"].numpy() if isinstance(d["face_uvs"], Tensor) else d["face_uvs"],
                                np.float32),
            mirror=np.asarray(d["mirror"].numpy() if isinstance(d["mirror"], Tensor) else d["mirror"], np.int64),
            subdivisions=int(d["subdivisions"]))


# --------------------------------------------------------------------------- config

@dataclass
class ModelConfig:
    """Sizes of :class:`CMRNet` (defaults: the release).

    Attributes:
        image_size: input crop side ``S`` (any size >= 48; the release uses 256).
        uv_height, uv_width: UV texture size ``Huv x Wuv`` (release 128 x 256); ``Wuv`` must
            be a multiple of 4 and ``Huv`` / ``Wuv / 2`` multiples of ``2**tex_upconv``.
        nz_feat: latent size (200).
        num_keypoints: K, rows of the keypoint assignment.
        texture: build the texture-flow head.
        tex_upconv: upsampling blocks of the texture decoder (5).
        tex_channels: channels of the decoder's first feature map (256).
        tex_min_channels: the decoder halves channels per block down to this (8).
        tex_fc_layers: FC layers from the latent to the first feature map (2).
        tex_convs: 3x3 convs per upsampling block (2).
        camera_head: ``quat`` (the paper's), ``6d`` or ``anchors``
            (:mod:`cmr_cli.model.camera_head`).
        num_anchors: anchor rotations of the ``anchors`` head (even).
        shape_smoothing: ``lam`` of the smooth shape basis (0: none, the release). Above 0 the
            predicted deformation is passed through ``(I + lam L)^-1``, ``L`` the mesh's
            graph Laplacian (:func:`smoothing_operator`), and so is each optimiser step's
            change of the mean shape (:meth:`CMRNet.smooth_mean_update`, called by the
            training step after the optimiser: smoothing the gradient instead would be
            undone by Adam's per-coordinate scaling), so neither can move one vertex without its
            neighbours (at ``lam`` 2 a one-vertex push keeps 13% of its height at that
            vertex, a sphere's smoothest fields over half) (the preconditioning of Nicolet et al., "Large Steps in Inverse Rendering of
            Geometry", SIGGRAPH Asia 2021). Not a loss: it changes what one step can do.
        latent_dropout: dropout probability on the latent before the shape, camera and
            texture heads, in training only (0: none, the release). No weights: a model with
            it predicts as one without.
        kp2d_head: a head of its own that regresses the ``K`` keypoints' 2D positions in the
            crop from the latent (not in the release). With the ``anchors`` camera head, an
            evaluating model then takes its camera from these keypoints
            (:func:`cmr_cli.model.camera_head.keypoint_hypothesis`: of the ``kp2d_top``
            best-scored anchors' hypotheses, the one whose rotated 3D keypoints fit them best,
            with the closed-form scale and translation); in training ``cam`` stays the head's.
        kp2d_top: the candidates of that choice (0: every anchor).
    """

    image_size: int = 256
    uv_height: int = 128
    uv_width: int = 256
    nz_feat: int = 200
    num_keypoints: int = 15
    texture: bool = True
    tex_upconv: int = 5
    tex_channels: int = 256
    tex_min_channels: int = 8
    tex_fc_layers: int = 2
    tex_convs: int = 2
    camera_head: str = "quat"
    num_anchors: int = 32
    shape_smoothing: float = 0.0
    latent_dropout: float = 0.0
    kp2d_head: bool = False
    kp2d_top: int = 5

    def validate(self) -> "ModelConfig":
        if self.image_size < 48:
            raise CmrError(f"image size must be at least 48 pixels, got {self.image_size}")
        if self.num_keypoints < 1:
            raise CmrError("a model needs at least one keypoint")
        if self.camera_head not in CAMERA_HEADS:
            raise CmrError(f"unknown camera head {self.camera_head!r} (heads: {', '.join(CAMERA_HEADS)})")
        if not (math.isfinite(self.shape_smoothing) and self.shape_smoothing >= 0):
            raise CmrError(f"shape smoothing must be 0 or more, got {self.shape_smoothing}")
        if not (math.isfinite(self.latent_dropout) and 0 <= self.latent_dropout < 1):
            raise CmrError(f"latent dropout must be in [0, 1), got {self.latent_dropout}")
        if self.kp2d_top < 0:
            raise CmrError(f"kp2d_top must be 0 or more, got {self.kp2d_top}")
        if self.camera_head == "anchors" and (self.num_anchors < 2 or self.num_anchors % 2):
            raise CmrError(f"the number of camera anchors must be even and at least 2, got {self.num_anchors}")
        if self.texture:
            f = 2 ** self.tex_upconv
            if self.uv_width % 4 or self.uv_height % f or (self.uv_width // 2) % f:
                raise CmrError(f"UV size {self.uv_height} x {self.uv_width} does not fit {self.tex_upconv} "
                               f"upsampling blocks: height and width / 2 must be multiples of {f}, "
                               "width a multiple of 4")
        return self

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: Mapping) -> "ModelConfig":
        names = {f.name for f in fields(ModelConfig)}
        return ModelConfig(**{k: v for k, v in d.items() if k in names})


def smoothing_operator(faces, num_verts: int, lam: float) -> np.ndarray:
    """``(V, V)`` float32 ``(I + lam L)^-1``, ``L = D - A`` the graph Laplacian of the
    mesh's edges (``faces (F, 3)``, 0-based; topology only, so the operator does not
    depend on the mesh's size or pose). Rows sum to 1, so it keeps a constant offset; it
    is symmetric and commutes with any symmetry of the mesh's graph, the mirror included."""
    e = _edges(faces)
    A = np.zeros((num_verts, num_verts))
    A[e[:, 0], e[:, 1]] = A[e[:, 1], e[:, 0]] = 1.0
    L = np.diag(A.sum(1)) - A
    return np.linalg.inv(np.eye(num_verts) + lam * L).astype(np.float32)


def _edges(faces) -> np.ndarray:
    """``(E, 2)`` int64 unique undirected edges ``a < b`` of ``faces (F, 3)``."""
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def free_smoothing_operators(mesh: "MeshTopology", lam: float) -> np.ndarray:
    """``(2, nf, nf)`` float32: :func:`smoothing_operator` acting on the free vertices
    (``nf = num_free``, ``[independent | left]``) of a mirror-symmetric mesh, for the x
    coordinate (``[0]``) and for y and z (``[1]``): mirroring the free vertices to all of
    them, smoothing, and keeping the free rows is one linear map per coordinate, since the
    mirror flips x (and zeroes the independent vertices' x) and keeps y and z.

    Solved on the free vertices alone. With ``M = I + lam L`` and the layout of
    :class:`MeshTopology` (vertex ``nf + j`` mirrors vertex ``num_indep + j``), a symmetric
    field ``[s_i, s_l, s_l]`` solves ``M s = [u_i, u_l, u_l]`` exactly when its free part
    solves ``R s_f = u`` with ``R = M[:nf, :nf] + [0 | M[:nf, nf:]]``; an antisymmetric one
    ``[0, s_l, -s_l]`` when ``(M[l, l] - M[l, r]) s_l = u_l``. So ``[1]`` is ``R^-1`` and
    ``[0]`` holds the inverse of the second, two dense ``nf``-sized inverses with NumPy (at
    642 vertices about 5 ms, and no SciPy import, which costs a fresh process 0.3-0.5 s).
    A checkpoint stores the result (:meth:`CMRNet.checkpoint_mesh`), checked at load by
    :func:`check_free_smoothing_operators`."""
    V, ni, nf = mesh.num_verts, mesh.num_indep, mesh.num_free
    ns = nf - ni
    if V != nf + ns:
        raise CmrError(f"mesh of {V} vertices is not {ni} on the plane and {ns} mirror pairs")
    e = _edges(mesh.faces)
    M = np.eye(V)
    np.add.at(M, (e[:, 0], e[:, 1]), -lam)
    np.add.at(M, (e[:, 1], e[:, 0]), -lam)
    M[np.diag_indices(V)] -= M.sum(1) - 1.0  # the degree: rows of I + lam L sum to 1
    R = M[:nf, :nf].copy()
    R[:, ni:] += M[:nf, nf:]
    Px = np.zeros((nf, nf))
    Px[ni:, ni:] = np.linalg.inv(M[ni:nf, ni:nf] - M[ni:nf, nf:])
    return np.stack([Px, np.linalg.inv(R)]).astype(np.float32)


def check_free_smoothing_operators(mesh: "MeshTopology", lam: float, P) -> str | None:
    """None when ``P (2, nf, nf)`` are :func:`free_smoothing_operators` of ``mesh`` at
    ``lam`` (to float32 precision), else what is wrong, in a few words.

    Checked without building them: for four fixed random fields on the free vertices, the
    operators' results, mirrored to all vertices, must satisfy ``(I + lam L) s = u`` (the
    mirrored input) to a relative residual of 1e-4; a sparse product over the edges, well
    under a millisecond at 642 vertices. Another mesh, another ``lam`` or damaged values
    leave residuals of order 0.1."""
    P = np.asarray(P.detach().cpu().numpy() if isinstance(P, Tensor) else P, np.float64)
    ni, nf = mesh.num_indep, mesh.num_free
    if P.shape != (2, nf, nf):
        return f"shape {tuple(P.shape)}, not (2, {nf}, {nf}) for the mesh's {nf} free vertices"
    if not np.isfinite(P).all():
        return "NaN/inf values"
    e = _edges(mesh.faces)
    deg = np.bincount(e.ravel(), minlength=mesh.num_verts).astype(np.float64)
    u = np.random.default_rng(0).standard_normal((nf, 4))
    worst = 0.0
    for k, sign in ((0, -1.0), (1, 1.0)):  # x: antisymmetric, the plane's x is 0; y, z: symmetric
        uk = u.copy()
        if sign < 0:
            uk[:ni] = 0.0
        s_f = P[k] @ u
        s, full_u = (np.concatenate([a, sign * a[ni:]]) for a in (s_f, uk))
        As = np.zeros_like(s)
        np.add.at(As, e[:, 0], s[e[:, 1]])
        np.add.at(As, e[:, 1], s[e[:, 0]])
        r = s + lam * (deg[:, None] * s - As) - full_u
        worst = max(worst, float(np.abs(r).max() / np.abs(full_u).max()))
    if worst > 1e-4:
        return f"they are not (I + {lam:g} L)^-1 of the mesh's edges (relative residual {worst:.2g})"
    return None


def apply_free_smoothing(P: Tensor, free: Tensor) -> Tensor:
    """``free (..., num_free, 3)`` through the operators ``P (2, nf, nf)`` of
    :func:`free_smoothing_operators` (``P[0]`` on x, ``P[1]`` on y and z): one product per
    operator for the whole batch."""
    P = P.to(free.dtype)
    nf = free.shape[-2]
    cols = free.movedim(-2, 0).reshape(nf, -1, 3)  # (nf, N, 3)
    x = P[0] @ cols[..., 0]
    yz = (P[1] @ cols[..., 1:].reshape(nf, -1)).reshape(nf, -1, 2)
    out = torch.cat([x[..., None], yz], dim=-1)  # (nf, N, 3)
    return out.reshape(nf, *free.shape[:-2], 3).movedim(0, -2)


class ModelOutput(NamedTuple):
    """What :meth:`CMRNet.forward` returns (B images, V vertices, K keypoints).

    Attributes:
        latent: ``(B, nz_feat)``.
        delta: ``(B, V, 3)`` symmetric deformation of the mean shape.
        verts: ``(B, V, 3)`` instance vertices ``mean + delta``, canonical frame.
        mean_verts: ``(V, 3)`` the learned mean shape.
        cam: ``(B, 7)`` predicted camera ``[s, tx, ty, q]`` (q unit, sign free).
        vert2kp: ``(K, V)`` keypoint assignment, rows sum to 1.
        kp3d: ``(B, K, 3)`` 3D keypoints ``vert2kp @ verts``.
        tex_flow: ``(B, Huv, Wuv, 2)`` texture flow in [-1, 1] (full, mirrored), or None.
        uv_image: ``(B, 3, Huv, Wuv)`` the input image sampled at the flow, or None.
        cam_head: the camera head's whole output (anchor scores and hypotheses for the
            ``anchors`` head), which its loss needs; ``cam`` is its ``cam`` (but see
            ``kp2d``).
        kp2d: ``(B, K, 2)`` the 2D keypoint head's positions, normalised crop coordinates
            (``x, y`` in [-1, 1] across the crop), or None without one
            (:attr:`ModelConfig.kp2d_head`); an evaluating model's ``cam`` is then the
            anchor hypothesis that fits them.
    """

    latent: Tensor
    delta: Tensor
    verts: Tensor
    mean_verts: Tensor
    cam: Tensor
    vert2kp: Tensor
    kp3d: Tensor
    tex_flow: Tensor | None
    uv_image: Tensor | None
    cam_head: CameraHeadOutput | None = None
    kp2d: Tensor | None = None

    def select(self, keep: Tensor) -> "ModelOutput":
        """The outputs of the images ``keep`` (``(B,)`` bool or indices) picks; the shared
        ``mean_verts`` and ``vert2kp`` as they are, ``cam_head`` dropped (None)."""
        def pick(t):
            return None if t is None else t[keep]

        return self._replace(latent=self.latent[keep], delta=self.delta[keep], verts=self.verts[keep],
                             cam=self.cam[keep], kp3d=self.kp3d[keep], tex_flow=pick(self.tex_flow),
                             uv_image=pick(self.uv_image), cam_head=None, kp2d=pick(self.kp2d))


# --------------------------------------------------------------------------- blocks

def _conv_bn(cin: int, cout: int, k: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(Conv2d(cin, cout, k, stride=stride, padding=(k - 1) // 2, bias=False),
                         nn.BatchNorm2d(cout), nn.LeakyReLU(0.2, inplace=True))


def _fc_stack(nin: int, nout: int, n: int) -> nn.Sequential:
    """``n`` x (Linear, BN, LeakyReLU 0.2); the Linear has no bias since BN removes it
    (a bias there only collects rounding noise, which Adam turns into full-size steps)."""
    layers: list[nn.Module] = []
    for _ in range(n):
        layers += [nn.Linear(nin, nout, bias=False), nn.BatchNorm1d(nout), nn.LeakyReLU(0.2, inplace=True)]
        nin = nout
    return nn.Sequential(*layers)


class Encoder(nn.Module):
    """ResNet-18 trunk, conv 4x4 stride 2 to 256 (BN, LeakyReLU 0.2), two FC (BN,
    LeakyReLU 0.2) to the latent.

    ``forward(x (B, 3, S, S) normalised) -> (B, nz_feat)``. At S = 256: 512 x 8 x 8 ->
    256 x 4 x 4 = 4096 -> 200 -> 200.
    """

    def __init__(self, image_size: int = 256, nz_feat: int = 200):
        super().__init__()
        self.resnet = ResNet18Trunk()
        n = trunk_output_size(image_size)
        self.enc_conv = _conv_bn(512, 256, 4, stride=2)
        m = (n + 2 * 1 - 4) // 2 + 1
        if m < 1:
            raise CmrError(f"image size {image_size} is too small for the encoder")
        self.enc_fc = _fc_stack(256 * m * m, nz_feat, 2)

    def forward(self, x: Tensor) -> Tensor:
        return self.enc_fc(self.enc_conv(self.resnet(x)).flatten(1))


class ShapePredictor(nn.Module):
    """``Linear(nz_feat, num_free * 3)`` deformation of the free vertices, weights N(0, 1e-4)
    (std), bias 0. ``forward(latent) -> (B, num_free, 3)``."""

    def __init__(self, nz_feat: int, num_free: int):
        super().__init__()
        self.pred_layer = nn.Linear(nz_feat, num_free * 3)
        if not is_meta_module(self.pred_layer):
            nn.init.normal_(self.pred_layer.weight, 0.0, 1e-4)
            nn.init.zeros_(self.pred_layer.bias)
        self.num_free = num_free

    def forward(self, feat: Tensor) -> Tensor:
        return self.pred_layer(feat).view(-1, self.num_free, 3)


def mirror_uv_half(half: Tensor) -> Tensor:
    """Full UV image from its ``u in [-1/2, 1/2]`` half by the object's mirror symmetry.

    Args:
        half: ``(B, C, H, W/2)`` the texels of columns ``W/4 .. 3W/4 - 1`` of the full image
            (``W/2`` even).

    Returns:
        ``(B, C, H, W)``: the reflection ``u -> 1 - u (mod 2)`` maps full column ``j`` to
        ``3W/2 - 1 - j`` on the right and ``W/2 - 1 - j`` on the left (texel centre to
        texel centre), so the right quarter is the flipped right half of ``half`` and the
        left quarter the flipped left half.
    """
    w2 = half.shape[-1]
    if w2 % 2:
        raise ValueError(f"the UV half must have an even width, got {w2}")
    q = w2 // 2
    return torch.cat([half[..., :q].flip(-1), half, half[..., q:].flip(-1)], dim=-1)


def sample_texture_from_flow(image: Tensor, flow: Tensor) -> Tensor:
    """Bilinearly sample ``image (B, C, H, W)`` at ``flow (B, Huv, Wuv, 2)`` (``grid_sample``
    order ``(x, y)`` in [-1, 1], ``align_corners=False``, border padding) ->
    ``(B, C, Huv, Wuv)``."""
    return F.grid_sample(image, flow, mode="bilinear", padding_mode="border", align_corners=False)


class TextureFlowPredictor(nn.Module):
    """Latent -> texture flow for the UV half, mirrored to the full UV image.

    FC stack (BN, LeakyReLU 0.2) to ``(tex_channels, Huv / 2^n, (Wuv / 2) / 2^n)``, then ``n``
    blocks of (bilinear x2 upsampling, ``tex_convs`` x conv 3x3 + BN + LeakyReLU 0.2,
    channels halving down to ``tex_min_channels``), a final conv 3x3 to 2 channels and
    ``tanh``. ``forward(latent) -> (B, Huv, Wuv, 2)``.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        n = cfg.tex_upconv
        self.h0 = cfg.uv_height // 2 ** n
        self.w0 = (cfg.uv_width // 2) // 2 ** n
        self.c0 = cfg.tex_channels
        self.fc = _fc_stack(cfg.nz_feat, self.c0 * self.h0 * self.w0, cfg.tex_fc_layers)
        blocks: list[nn.Module] = []
        c = self.c0
        for _ in range(n):
            cout = max(c // 2, cfg.tex_min_channels)
            blocks.append(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False))
            for k in range(cfg.tex_convs):
                blocks.append(_conv_bn(c if k == 0 else cout, cout, 3))
            c = cout
        self.decoder = nn.Sequential(*blocks)
        self.final = nn.Conv2d(c, 2, 3, padding=1)

    def forward(self, feat: Tensor) -> Tensor:
        x = self.fc(feat).view(-1, self.c0, self.h0, self.w0)
        half = torch.tanh(self.final(self.decoder(x)))  # (B, 2, Huv, Wuv/2)
        return mirror_uv_half(half).permute(0, 2, 3, 1)


# --------------------------------------------------------------------------- the model

class CMRNet(nn.Module):
    """Image -> (shape, camera, texture) with the learned mean shape and keypoint
    assignment.

    Args:
        cfg: sizes (:class:`ModelConfig`).
        mesh: the topology; ``mesh.verts[:num_free]`` initialises the mean shape.

    Parameters learned across the data set: ``mean_free`` ``(num_free, 3)`` and
    ``vert2kp_logits`` ``(K, V)`` (zeros: uniform rows). Buffers ``faces`` ``(F, 3)`` and
    ``face_uvs`` ``(F, 3, 2)`` travel with ``.to(device)``.
    """

    def __init__(self, cfg: ModelConfig, mesh: MeshTopology, smoother: Tensor | None = None):
        super().__init__()
        self.cfg = cfg.validate()
        self.mesh = mesh
        self.encoder = Encoder(cfg.image_size, cfg.nz_feat)
        self.shape_predictor = ShapePredictor(cfg.nz_feat, mesh.num_free)
        self.cam_predictor = CameraHead(cfg.nz_feat, cfg.camera_head, cfg.num_anchors)
        self.texture_predictor = TextureFlowPredictor(cfg) if cfg.texture else None
        self.kp2d_predictor = nn.Linear(cfg.nz_feat, 2 * cfg.num_keypoints) if cfg.kp2d_head else None
        if self.kp2d_predictor is not None and not is_meta_module(self.kp2d_predictor):
            nn.init.normal_(self.kp2d_predictor.weight, 0.0, 1e-3)  # starts near the crop's centre
            nn.init.zeros_(self.kp2d_predictor.bias)
        self.mean_free = nn.Parameter(torch.from_numpy(np.asarray(mesh.verts[:mesh.num_free], np.float32)).clone())
        self.vert2kp_logits = nn.Parameter(torch.zeros(cfg.num_keypoints, mesh.num_verts))
        # Not in the state dict: made on the CPU from the mesh, also when the module is built
        # on the ``meta`` device (see :func:`cmr_cli.model.load.load_model`).
        self.register_buffer("faces", torch.from_numpy(np.asarray(mesh.faces, np.int64)).clone(), persistent=False)
        self.register_buffer("face_uvs", torch.from_numpy(np.asarray(mesh.face_uvs, np.float32)).clone(),
                             persistent=False)
        if cfg.shape_smoothing > 0 and smoother is None:
            smoother = torch.from_numpy(free_smoothing_operators(mesh, cfg.shape_smoothing))
        elif cfg.shape_smoothing > 0:  # a checkpoint's, checked by the loader
            smoother = smoother.detach().to("cpu", torch.float32).clone()
        self.register_buffer("smoother", smoother if cfg.shape_smoothing > 0 else None, persistent=False)
        self.register_buffer("pix_mean", torch.tensor(IMAGENET_MEAN, device="cpu").view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pix_std", torch.tensor(IMAGENET_STD, device="cpu").view(1, 3, 1, 1), persistent=False)

    @property
    def num_indep(self) -> int:
        return self.mesh.num_indep

    def checkpoint_mesh(self) -> dict:
        """The checkpoint's ``mesh`` entry: :meth:`MeshTopology.to_dict`, plus, with a smooth
        shape basis, its operators (``smoothing_operators`` ``(2, nf, nf)`` float32 and
        ``smoothing_lam``), so loading builds none (:func:`cmr_cli.model.load.load_model`
        checks them against the mesh). Readers that do not know the two keys ignore them."""
        d = self.mesh.to_dict()
        if self.smoother is not None:
            d.update(smoothing_operators=self.smoother.detach().cpu().clone(),
                     smoothing_lam=float(self.cfg.shape_smoothing))
        return d

    @torch.no_grad()
    def smooth_mean_update(self, before: Tensor) -> None:
        """Replace the mean shape's change since ``before (num_free, 3)`` (its value before
        an optimiser step) by that change through the smooth shape basis
        (:meth:`smooth_free`); nothing without one."""
        if self.smoother is not None:
            self.mean_free.copy_(before + self.smooth_free(self.mean_free - before))

    def smooth_free(self, free: Tensor) -> Tensor:
        """``free (..., num_free, 3)`` through the smooth shape basis (unchanged without one):
        mirrored to all vertices, smoothed, and the free vertices taken back, so the result
        stays exactly symmetric."""
        return free if self.smoother is None else apply_free_smoothing(self.smoother, free)

    def mean_shape(self) -> Tensor:
        """``(V, 3)`` the learned mean shape, symmetric."""
        return expand_free(self.mean_free, self.mesh.num_indep)

    def vert2kp(self) -> Tensor:
        """``(K, V)`` row-softmax keypoint assignment."""
        return torch.softmax(self.vert2kp_logits, dim=-1)

    def encode(self, image: Tensor) -> Tensor:
        """``(B, 3, S, S)`` in [0, 1] -> latent ``(B, nz_feat)``."""
        if image.dim() != 4 or image.shape[1] != 3:
            raise CmrError(f"images must be B x 3 x H x W, got {tuple(image.shape)}")
        return self.encoder((image - self.pix_mean) / self.pix_std)

    def forward(self, image: Tensor, texture: bool = True) -> ModelOutput:
        """Predict for ``image (B, 3, S, S)`` in [0, 1]; ``texture=False`` skips the
        texture head (its outputs are None)."""
        feat = self.encode(image)
        if self.training and self.cfg.latent_dropout > 0:
            feat = F.dropout(feat, self.cfg.latent_dropout, training=True)
        delta = expand_free(self.smooth_free(self.shape_predictor(feat)), self.mesh.num_indep)
        mean = self.mean_shape()
        verts = mean[None] + delta
        head = self.cam_predictor(feat)
        cam = head.cam
        A = self.vert2kp()
        kp3d = torch.einsum("kv,bvc->bkc", A, verts)
        kp2d = None
        if self.kp2d_predictor is not None:
            kp2d = self.kp2d_predictor(feat).view(feat.shape[0], -1, 2)
            if not self.training and head.hyp_quats is not None:
                cam = keypoint_camera(head, kp3d, kp2d, self.cfg.kp2d_top)
        flow = uv = None
        if texture and self.texture_predictor is not None:
            flow = self.texture_predictor(feat)
            uv = sample_texture_from_flow(image, flow)
        return ModelOutput(feat, delta, verts, mean, cam, A, kp3d, flow, uv, head, kp2d)
