"""A checkpoint loaded for inference, batched prediction and the texture modes.

Typical use::

    from cmr_cli.predict.predictor import Predictor
    from cmr_cli.predict.preprocess import prepare_image

    pr = Predictor.load("models/cub-photos-cpu.pt", device="auto")
    crop = prepare_image("bird.jpg", pr.crop_size)
    [pred] = pr.predict([crop], ["bird.jpg"])          # list of Prediction: the one pass

    # fitted to the photo, as cmr predict does by default (cmr_cli.predict.refine)
    from cmr_cli.predict.refine import RefineSettings, prepare_fits

    crop = prepare_image("bird.jpg", pr.crop_size, detail_size=256)
    pr.mirror_scores = True
    [fit] = prepare_fits(pr, [crop], ["bird.jpg"])      # GrabCut's mask (or a CmrError)
    [pred] = pr.predict([crop], ["bird.jpg"], targets=[fit.target], keypoints=[fit.keypoints],
                        refine=RefineSettings())

Texture modes (``texture_mode``):

- ``predicted``: the model's texture flow -- each texel copies the input pixel the flow
  points at (the paper's method).
- ``sampled``: the paper's appendix baseline. Every texel is a point on the predicted
  mesh (its sphere direction's face and barycentrics, from rasterising the spherical UV
  map once per topology); the point is projected with the predicted camera, and where it
  is visible (no nearer surface in the depth map of the mesh rendered from that camera)
  the texel takes the input pixel it lands on (from a 256 px crop of the same box,
  :data:`SAMPLED_DETAIL_SIZE`, not the network's smaller input, where one is given). A texel whose own point is hidden takes
  its mirror texel's colour when that one is visible (the object is symmetric); texels
  seen neither way stay magenta (:data:`HOLE_COLOUR`).

Half-precision checkpoints (and those without optimizer state) load the same way: the
weights are cast to float32.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..camera import project, project_with_depth
from ..errors import CmrError
from .preprocess import InputCrop
from .result import Prediction, crop_to_image

__all__ = ["MODEL_ENV", "DEFAULT_MODEL_NAME", "HOLE_COLOUR", "SAMPLED_DETAIL_SIZE", "default_model_path", "resolve_model_path",
           "Predictor", "TexelTable", "texel_table", "sampled_uv_image", "mirror_texel_index"]

MODEL_ENV = "CMR_MODEL"
DEFAULT_MODEL_NAME = "cub-photos-cpu.pt"
DEFAULT_MIRROR_SCORES = False
"""Whether :meth:`Predictor.run` averages the anchor scores of an image and its mirror by default."""
SAMPLED_DETAIL_SIZE = 256
"""Crop size the ``sampled`` texture paints from (the release's input size)."""
HOLE_COLOUR = (1.0, 0.0, 1.0)
"""Magenta: texels of a ``sampled`` texture that no visible pixel paints."""


def default_model_path() -> Path:
    """``<repo>/models/cub-photos-cpu.pt`` (the bird model for photos), found relative to the package."""
    import cmr_cli

    return Path(cmr_cli.__file__).resolve().parents[1] / "models" / DEFAULT_MODEL_NAME


def resolve_model_path(model: str | os.PathLike | None) -> Path:
    """``model``, else ``$CMR_MODEL``, else :func:`default_model_path`; a clear error when
    none exists (naming ``$CMR_MODEL`` when that is where the path came from)."""
    if model is not None:
        return Path(model)
    env = os.environ.get(MODEL_ENV)
    if env:
        if not os.path.exists(env):
            raise CmrError(f"${MODEL_ENV} names this checkpoint, which does not exist: set ${MODEL_ENV} to a "
                           "checkpoint written by `cmr train`, unset it for the demo model, or pass --model", env)
        return Path(env)
    p = default_model_path()
    if not p.is_file():
        raise CmrError(f"no model given and the default model is missing: pass --model CKPT (or set {MODEL_ENV})", p)
    return p


# --------------------------------------------------------------------------- sampled texture

class TexelTable(NamedTuple):
    """Which mesh point every texel of an ``H x W`` spherical UV image shows.

    Attributes:
        face: ``(H * W,)`` long face index per texel (row-major).
        bary: ``(H * W, 3)`` float32 barycentrics in that face.
        mirror: ``(H * W,)`` long index of the mirror texel (``u -> 1 - u mod 2``).
        size: ``(H, W)``.
    """

    face: Tensor
    bary: Tensor
    mirror: Tensor
    size: tuple[int, int]

    def to(self, device) -> "TexelTable":
        return TexelTable(self.face.to(device), self.bary.to(device), self.mirror.to(device), self.size)


def mirror_texel_index(H: int, W: int) -> np.ndarray:
    """``(H * W,)`` flat index of each texel's mirror: column ``j -> (3W/2 - 1 - j) mod W``
    (the reflection ``u -> 1 - u (mod 2)`` of :func:`cmr_cli.model.net.mirror_uv_half`)."""
    j = np.arange(W)
    jm = (3 * W // 2 - 1 - j) % W
    return (np.arange(H)[:, None] * W + jm[None, :]).reshape(-1).astype(np.int64)


def texel_table(faces: np.ndarray, face_uvs: np.ndarray, H: int, W: int) -> TexelTable:
    """Rasterise the spherical UV map ``face_uvs (F, 3, 2)`` (in [-1, 1], ``u`` past 1 on
    seam faces, which are also rasterised shifted by -2 so they wrap) into an ``H x W``
    table of (face, barycentrics)."""
    from ..export.atlas import rasterize_atlas

    fu = np.asarray(face_uvs, np.float64)
    F_ = len(fu)
    img = (fu + 1.0) / 2.0  # image convention: texel j centred at (j + 0.5) / W
    wrap = np.flatnonzero(img[:, :, 0].max(1) > 1.0)
    shifted = img[wrap].copy()
    shifted[:, :, 0] -= 1.0
    allc = np.concatenate([img, shifted])
    fid_of = np.concatenate([np.arange(F_), wrap])
    tri = np.arange(3 * len(allc)).reshape(-1, 3)
    pix, fid, bary, _inside = rasterize_atlas(allc.reshape(-1, 2), tri, (int(H), int(W)), gutter=1.5)
    face = np.zeros(H * W, np.int64)
    b = np.zeros((H * W, 3), np.float32)
    b[:, 0] = 1.0
    face[pix] = fid_of[fid]
    b[pix] = bary
    if len(np.unique(pix)) < H * W:  # any texel the rasteriser missed: nearest assigned one
        import cv2

        covered = np.zeros(H * W, bool)
        covered[pix] = True
        _, labels = cv2.distanceTransformWithLabels((~covered).reshape(H, W).view(np.uint8), cv2.DIST_L2, 5,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
        src = np.flatnonzero(covered)
        empty = np.flatnonzero(~covered)
        nearest = src[labels.reshape(-1)[empty] - 1]
        face[empty], b[empty] = face[nearest], b[nearest]
    return TexelTable(torch.from_numpy(face), torch.from_numpy(b), torch.from_numpy(mirror_texel_index(H, W)),
                      (int(H), int(W)))


def sampled_uv_image(image: Tensor, verts: Tensor, cam: Tensor, faces: Tensor, table: TexelTable,
                     depth_tol: float = 0.1) -> tuple[Tensor, Tensor]:
    """The appendix baseline texture (see the module doc).

    Args:
        image: ``(B, 3, S, S)`` crops in [0, 1].
        verts: ``(B, V, 3)`` predicted vertices; ``cam`` ``(B, 7)`` predicted cameras.
        faces: ``(F, 3)`` long.
        table: :func:`texel_table` of the mesh's UV map, on the same device.
        depth_tol: a texel is visible when its depth is within ``depth_tol * s`` of the
            depth map (``s`` the camera scale; the mesh is about ``2 s`` deep).

    Returns:
        ``(uv_image (B, 3, H, W), painted (B, H, W) bool)``; unpainted texels are magenta.
    """
    from ..render import RasterSettings, rasterize

    B, _, S, _ = image.shape
    H, W = table.size
    tri = verts[:, faces[table.face]]  # (B, T, 3, 3)
    pts = (table.bary[None, :, :, None] * tri).sum(2)  # (B, T, 3)
    p = project_with_depth(pts, cam)
    shift = 1.0 / S
    ndc = torch.cat([p[..., :2] + shift, p[..., 2:]], -1)
    vn = project_with_depth(verts, cam)
    # A hundredth of a pixel off the grid: on a symmetric mesh the plane x = 0 (and the
    # poles) project exactly onto pixel centres, where the rasteriser's edge ties can
    # leave the front faces out and report a face behind them.
    vn = torch.cat([vn[..., :1] + shift + 0.013 / S, vn[..., 1:2] + shift + 0.007 / S, vn[..., 2:]], -1)
    frag = rasterize(vn, faces, RasterSettings(image_size=S, faces_per_pixel=1, blur_radius=0.0))
    big = 1e9
    zbuf = torch.where(frag.pix_to_face[..., 0] >= 0, frag.zbuf[..., 0], torch.full_like(frag.zbuf[..., 0], big))
    # A pixel no face covers (its centre exactly on a shared vertex or edge) takes the
    # nearest depth of its 3 x 3 neighbours.
    zbuf = torch.where(zbuf < big / 2, zbuf, -F.max_pool2d(-zbuf[:, None], 3, stride=1, padding=1)[:, 0])
    col = ((ndc[..., 0] + 1.0) * S / 2.0).floor().long()
    row = ((ndc[..., 1] + 1.0) * S / 2.0).floor().long()
    inside = (col >= 0) & (col < S) & (row >= 0) & (row < S)
    flat = (row.clamp(0, S - 1) * S + col.clamp(0, S - 1))
    zmap = zbuf.reshape(B, -1).gather(1, flat)
    tol = depth_tol * cam[:, :1].abs()
    vis = inside & (zmap < big / 2) & (ndc[..., 2] <= zmap + tol)
    colour = F.grid_sample(image, ndc[:, None, :, :2], mode="bilinear", padding_mode="border",
                           align_corners=False)[:, :, 0]  # (B, 3, T)
    mvis = vis[:, table.mirror]
    mcol = colour[:, :, table.mirror]
    hole = colour.new_tensor(HOLE_COLOUR)[None, :, None]
    out = torch.where(vis[:, None], colour, torch.where(mvis[:, None], mcol, hole))
    return out.reshape(B, 3, H, W), (vis | mvis).reshape(B, H, W)


# --------------------------------------------------------------------------- the predictor

class Predictor:
    """A CMR model ready for inference.

    Attributes:
        net: the :class:`~cmr_cli.model.CMRNet` in eval mode, float32, on ``device``.
        checkpoint: the :class:`~cmr_cli.checkpoint.Checkpoint` (weights dropped).
        path: the checkpoint file.
        crop_size: the network's input side ``S``.
        category: the category name; ``keypoint_names`` its K names.
    """

    def __init__(self, net, checkpoint, path: Path, device: torch.device):
        self.net = net
        self.checkpoint = checkpoint
        self.path = Path(path)
        self.device = device
        self.crop_size = int(net.cfg.image_size)
        cat = checkpoint.category or {}
        self.category = str(cat.get("name", ""))
        names = cat.get("keypoints") or [f"kp{i}" for i in range(net.cfg.num_keypoints)]
        self.keypoint_names = [str(n) for n in names]
        self.faces_np = net.faces.cpu().numpy()
        self.face_uvs_np = net.face_uvs.cpu().numpy()
        with torch.no_grad():
            self.mean_verts_np = net.mean_shape().float().cpu().numpy()
        self._table: TexelTable | None = None
        self.mirror_scores = DEFAULT_MIRROR_SCORES

    @classmethod
    def load(cls, checkpoint: str | os.PathLike | None = None, device: str = "auto") -> "Predictor":
        """Load ``checkpoint`` (None: :func:`resolve_model_path`) on ``device``
        (``auto`` | ``cpu`` | ``cuda``). Floating-point weights of any precision are cast to
        float32; the optimizer state is not needed.

        Raises:
            CmrError: missing / corrupt / foreign checkpoint, one this cmr cannot build, or one
                holding a NaN or infinite weight (named).
        """
        from ..model.load import checkpoint_file, load_model
        from ..utils import resolve_device

        path = checkpoint_file(resolve_model_path(checkpoint),
                               "--model" if checkpoint is not None else f"${MODEL_ENV}" if os.environ.get(MODEL_ENV)
                               else None)
        dev = resolve_device(device)
        net, ck = load_model(path, dev)
        if not net.cfg.texture:
            raise CmrError("checkpoint's model has no texture head (trained with --no-texture); "
                           "cmr predict needs one", path)
        for p_ in net.parameters():
            p_.requires_grad_(False)
        return cls(net, ck, path, dev)

    @property
    def auto_atlas_size(self) -> int:
        """The default atlas side for this model (:func:`cmr_cli.export.atlas.auto_atlas_size`
        of its UV width)."""
        from ..export.atlas import auto_atlas_size

        return auto_atlas_size(self.net.cfg.uv_width)

    def texel_table(self) -> TexelTable:
        """The :func:`texel_table` of the model's UV map (built once, on the device)."""
        if self._table is None:
            cfg = self.net.cfg
            self._table = texel_table(self.faces_np, self.face_uvs_np, cfg.uv_height, cfg.uv_width).to(self.device)
        return self._table

    def batch_tensor(self, crops: Sequence[InputCrop], field: str = "image") -> Tensor:
        """``(B, 3, S, S)`` float32 in [0, 1] on the device from the crops' uint8 images
        (``field="detail"``: their larger crops)."""
        arr = np.stack([getattr(c, field) for c in crops])  # (B, S, S, 3) uint8
        t = torch.from_numpy(arr).to(self.device, non_blocking=True)
        return t.permute(0, 3, 1, 2).float().div_(255.0)

    @torch.no_grad()
    def run(self, image: Tensor, texture_mode: str = "predicted", detail: Tensor | None = None,
            mirror: bool | None = None):
        """The network on ``image (B, 3, S, S)``: ``(ModelOutput, uv_image (B, 3, Huv, Wuv))``
        with the texture of ``texture_mode`` (``predicted`` | ``sampled``); ``sampled``
        paints from ``detail (B, 3, T, T)`` (the same crops, larger) when given.

        ``mirror`` (None: :attr:`mirror_scores`): with an ``anchors`` camera head, the
        anchor is chosen by the scores of the image and of its mirror averaged
        (:func:`cmr_cli.model.camera_head.mirror_averaged`; one more pass of the encoder)."""
        if texture_mode not in ("predicted", "sampled"):
            raise CmrError(f"unknown texture mode {texture_mode!r}: use predicted or sampled")
        out = self.net(image, texture=texture_mode == "predicted")
        use_mirror = self.mirror_scores if mirror is None else bool(mirror)
        if use_mirror and out.cam_head is not None and out.cam_head.kind == "anchors":
            from ..model.camera_head import keypoint_camera, mirror_averaged

            flipped = self.net.cam_predictor(self.net.encode(image.flip(-1)))
            head = mirror_averaged(out.cam_head, flipped)
            # A model with a 2D keypoint head picks among the averaged scores' best by its keypoints.
            cam = head.cam if out.kp2d is None else keypoint_camera(head, out.kp3d, out.kp2d, self.net.cfg.kp2d_top)
            out = out._replace(cam=cam, cam_head=head)
        if texture_mode == "predicted":
            uv = out.uv_image
        else:
            src = image if detail is None else detail
            uv, _ = sampled_uv_image(src, out.verts, out.cam, self.net.faces, self.texel_table())
        return out, uv.clamp(0.0, 1.0)

    @torch.no_grad()
    def predict(self, crops: Sequence[InputCrop], sources: Sequence[str], texture_mode: str = "predicted",
                errors: str = "raise", targets: Sequence[np.ndarray | None] | None = None,
                keypoints: Sequence[np.ndarray | None] | None = None, refine=None) -> list:
        """One :class:`Prediction` per crop (one batch through the network); ``sampled``
        paints from the crops' ``detail`` images when they all have one.

        With ``refine`` (a :class:`~cmr_cli.predict.refine.RefineSettings`), each crop
        whose ``targets[i]`` is a ``(M, M)`` mask in [0, 1] in the crop's pixels is fitted
        to it (:func:`cmr_cli.predict.refine.refine`; ``keypoints[i]``, a ``(K, 3)``
        array of normalised crop coordinates and visibility, or None, adds the user's
        keypoints), and its texture is taken again from the image: every texel whose
        point of the refined mesh (or its mirror's) is visible from the refined camera
        takes the pixel it lands on (from the crop's ``detail`` image when it has one),
        the others keep the predicted texture. The Prediction's :attr:`refine` says what
        the fit did.

        An image whose prediction is not valid (NaN or infinite outputs) is a
        :class:`CmrError` naming its source: raised (``errors="raise"``), or put in the
        list in the place of its Prediction (``errors="keep"``, so a batch can skip that
        image and keep the others)."""
        if errors not in ("raise", "keep"):
            raise ValueError(f"errors must be 'raise' or 'keep', got {errors!r}")
        if len(crops) != len(sources):
            raise ValueError("one source name per crop")
        if not crops:
            return []
        image = self.batch_tensor(crops)
        detail = None
        if all(c.detail is not None for c in crops) and (texture_mode == "sampled" or refine is not None):
            detail = self.batch_tensor(crops, "detail")
        out, uv = self.run(image, texture_mode, detail)
        infos: list[dict] = [{} for _ in crops]
        if refine is not None and targets is not None:
            out, uv, infos = self._refine(out, uv, image if detail is None else detail, targets, keypoints, refine)
        kp_n = project(out.kp3d, out.cam)
        # One device -> host copy per tensor.
        verts, cam, kp3, kpn, uvn = (t.float().cpu().numpy() for t in (out.verts, out.cam, out.kp3d, kp_n, uv))
        res = []
        for i, (c, src) in enumerate(zip(crops, sources)):
            box = c.box.as_array()
            try:
                res.append(Prediction(
                    source=str(src), verts=verts[i], faces=self.faces_np, face_uvs=self.face_uvs_np, cam=cam[i],
                    crop=box, uv_image=uvn[i], kp3d=kp3[i], kp2d=crop_to_image(kpn[i], box),
                    keypoint_names=self.keypoint_names, category=self.category, mean_verts=self.mean_verts_np,
                    texture_mode=texture_mode, image_size=np.array(c.image_size, np.int64),
                    crop_size=self.crop_size, crop_from=c.box.source, model=str(self.path), refine=infos[i]))
            except ValueError as e:
                err = CmrError(f"the model ({self.path.name}) gave no valid prediction for this image: {e}", src)
                if errors == "raise":
                    raise err from e
                res.append(err)
        return res

    def _refine(self, out, uv: Tensor, src: Tensor, targets, keypoints, settings):
        """:meth:`predict`'s fit of the images that have a target: ``(out, uv, infos)``
        with those images' vertices, cameras, keypoints and textures replaced."""
        from .refine import refine

        keep = [i for i, t in enumerate(targets) if t is not None]
        infos: list[dict] = [{} for _ in targets]
        if not keep:
            return out, uv, infos
        idx = torch.tensor(keep, device=self.device)
        tgt = torch.from_numpy(np.stack([np.asarray(targets[i], np.float32) for i in keep])).to(self.device)
        kp = None
        if keypoints is not None and any(keypoints[i] is not None for i in keep):
            K = len(self.keypoint_names)
            kp = torch.zeros(len(keep), K, 3)
            for j, i in enumerate(keep):
                if keypoints[i] is not None:
                    kp[j] = torch.from_numpy(np.asarray(keypoints[i], np.float32))
            kp = kp.to(self.device)
        head = out.cam_head
        sub = out._replace(verts=out.verts[idx], cam=out.cam[idx], kp3d=out.kp3d[idx], delta=out.delta[idx],
                           cam_head=None if head is None else head._replace(
                               cam=head.cam[idx], logits=None if head.logits is None else head.logits[idx],
                               hyp_quats=None if head.hyp_quats is None else head.hyp_quats[idx]))
        with torch.enable_grad():
            r = refine(self.net, sub, tgt, kp, settings)
        verts, cam, kp3d = out.verts.clone(), out.cam.clone(), out.kp3d.clone()
        verts[idx], cam[idx], kp3d[idx] = r.verts, r.cam, r.kp3d
        sampled, painted = sampled_uv_image(src[idx], r.verts, r.cam, self.net.faces, self.texel_table())
        uv = uv.clone()
        uv[idx] = torch.where(painted[:, None], sampled.clamp(0.0, 1.0), uv[idx])
        per = r.seconds / len(keep)
        for j, i in enumerate(keep):
            infos[i] = {"steps": int(r.steps), "iou_before": float(r.iou_before[j]),
                        "iou_after": float(r.iou_after[j]), "hypothesis": int(r.hypothesis[j]),
                        "network_hypothesis": int(r.network_hypothesis[j]),
                        "keypoints": bool(kp is not None and bool((kp[j, :, 2] > 0).any())),
                        "seconds": round(per, 4)}
        return out._replace(verts=verts, cam=cam, kp3d=kp3d), uv, infos
