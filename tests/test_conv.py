"""The CPU route of :class:`cmr_cli.model.conv.Conv2d` for tiny outputs equals ``F.conv2d``."""

import pytest
import torch
import torch.nn.functional as F

from cmr_cli.model.conv import SMALL_OUTPUT, Conv2d, conv2d_unfold


@pytest.mark.parametrize("shape,w,stride,pad,bias", [
    ((3, 16, 2, 2), (24, 16, 3, 3), 1, 1, False),   # layer4 at 64 px crops
    ((3, 8, 4, 4), (12, 8, 3, 3), 2, 1, True),      # stride 2, 4x4 -> 2x2
    ((2, 16, 2, 2), (8, 16, 4, 4), 2, 1, False),    # the encoder's 4x4 conv to 1x1
    ((2, 5, 3, 7), (4, 5, 1, 3), (1, 2), (0, 1), True),
    ((2, 6, 8, 8), (7, 6, 3, 3), 1, 1, True),       # a large output: same formula
])
def test_unfold_matches_conv2d(shape, w, stride, pad, bias):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(*shape, generator=g, dtype=torch.float64, requires_grad=True)
    wt = torch.randn(*w, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(w[0], generator=g, dtype=torch.float64, requires_grad=True) if bias else None
    st = stride if isinstance(stride, tuple) else (stride, stride)
    pd = pad if isinstance(pad, tuple) else (pad, pad)
    ref = F.conv2d(x, wt, b, st, pd)
    got = conv2d_unfold(x, wt, b, st, pd)
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    gy = torch.randn_like(ref)
    inputs = (x, wt) + ((b,) if bias else ())
    g_ref = torch.autograd.grad(ref, inputs, gy)
    g_got = torch.autograd.grad(got, inputs, gy)
    for a, r in zip(g_got, g_ref):
        torch.testing.assert_close(a, r, rtol=1e-12, atol=1e-12)


def test_conv2d_module_routes_only_tiny_cpu_outputs():
    torch.manual_seed(0)
    c = Conv2d(8, 4, 3, padding=1, bias=False)
    assert c._small(torch.zeros(1, 8, 2, 2))
    assert not c._small(torch.zeros(1, 8, 3, 3))  # 9 > SMALL_OUTPUT positions
    assert SMALL_OUTPUT == 4
    ref = torch.nn.Conv2d(8, 4, 3, padding=1, bias=False)
    ref.load_state_dict(c.state_dict())
    assert list(c.state_dict()) == list(ref.state_dict()) == ["weight"]
    for hw in (2, 5):
        x = torch.randn(2, 8, hw, hw)
        torch.testing.assert_close(c(x), ref(x), rtol=1e-5, atol=1e-5)
