"""Fitting through the renderer: a shape from three silhouettes, a camera from one."""

import math

import pytest
import torch

from cmr_cli.camera import (axis_angle_to_rotmat, project_with_depth, quat_to_rotmat,
                            rotation_error_deg, rotmat_to_quat)
from cmr_cli.mesh import Laplacian, smoothness_energy, symmetric_icosphere
from cmr_cli.render import RasterSettings, hard_silhouette, rasterize, render_silhouette

from test_render import bumpy_sphere, cameras, iou


@pytest.fixture(autouse=True)
def one_thread():
    """These loops run many small steps; on a shared 2-core machine one thread is faster."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_fit_shape_from_three_silhouettes():
    torch.manual_seed(0)
    size = 64
    soft, hard = RasterSettings(size), RasterSettings(size, faces_per_pixel=1, blur_radius=0.0)
    tv, tf = bumpy_sphere(level=3, seed=1)
    cams = cameras([(0.0, 0.0, 0.0), (math.pi / 2, 0.0, 0.0), (0.0, math.pi / 2, 0.0)],
                   scale=0.6, dtype=torch.float32)
    target_v = torch.as_tensor(tv, dtype=torch.float32)[None].expand(3, -1, -1)
    target_pv = project_with_depth(target_v, cams)
    target = render_silhouette(target_pv, torch.as_tensor(tf), soft)
    target_mask = hard_silhouette(rasterize(target_pv, torch.as_tensor(tf), hard))

    sphere = symmetric_icosphere(3)
    faces = torch.as_tensor(sphere.faces)
    lap = Laplacian(sphere.verts, sphere.faces)
    base = torch.as_tensor(sphere.verts, dtype=torch.float32)
    delta = torch.zeros_like(base, requires_grad=True)
    opt = torch.optim.Adam([delta], lr=0.01)

    def masks():
        pv = project_with_depth((base + delta).detach()[None].expand(3, -1, -1), cams)
        return hard_silhouette(rasterize(pv, faces, hard))

    start = min(iou(m, t) for m, t in zip(masks(), target_mask))
    for _ in range(60):
        v = base + delta
        sil = render_silhouette(project_with_depth(v[None].expand(3, -1, -1), cams), faces, soft)
        loss = ((sil - target) ** 2).mean() + 0.01 * smoothness_energy(lap, v[None])
        opt.zero_grad()
        loss.backward()
        opt.step()
    final = [iou(m, t) for m, t in zip(masks(), target_mask)]
    assert start < 0.9
    assert min(final) >= 0.95, final


def test_fit_camera_rotation_and_scale():
    size = 64
    s = RasterSettings(size)
    tv, tf = bumpy_sphere(level=3, seed=2)
    faces = torch.as_tensor(tf)
    v = torch.as_tensor(tv, dtype=torch.float32)[None]
    true = cameras([(0.7, 0.4, 0.3)], scale=0.65, dtype=torch.float32)
    R_true = quat_to_rotmat(true[:, 3:])
    target = render_silhouette(project_with_depth(v, true), faces, s)
    axis = torch.nn.functional.normalize(torch.tensor([[0.3, -0.8, 0.5]]), dim=-1)
    R0 = axis_angle_to_rotmat(axis * math.radians(20.0)) @ R_true  # 20 degrees off
    aa = torch.zeros(1, 3, requires_grad=True)
    log_scale = torch.tensor([math.log(0.8)], requires_grad=True)
    opt = torch.optim.Adam([aa, log_scale], lr=0.02)
    for _ in range(100):
        R = axis_angle_to_rotmat(aa) @ R0
        cam = torch.cat([log_scale.exp()[:, None], true[:, 1:3], rotmat_to_quat(R)], dim=1)
        loss = ((render_silhouette(project_with_depth(v, cam), faces, s) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    R = axis_angle_to_rotmat(aa.detach()) @ R0
    assert rotation_error_deg(R, R_true).item() < 2.0
    assert abs(log_scale.exp().item() - 0.65) < 0.01
