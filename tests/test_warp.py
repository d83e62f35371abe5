import math

import pytest
import torch
import torch.nn.functional as F

import epc_ops
from conftest import assert_close, strided_variants


def grid_sample_warp(x, flow, padding_mode):
    B, _, H, W = x.shape
    ys, xs = torch.meshgrid(torch.arange(H, dtype=x.dtype), torch.arange(W, dtype=x.dtype), indexing="ij")
    gx = 2 * (xs + flow[:, 0]) / max(W - 1, 1) - 1
    gy = 2 * (ys + flow[:, 1]) / max(H - 1, 1) - 1
    return F.grid_sample(x, torch.stack([gx, gy], -1), padding_mode=padding_mode, align_corners=True)


@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=str)
@pytest.mark.parametrize("shape", [(2, 3, 9, 11), (1, 1, 6, 7), (3, 2, 4, 5), (1, 4, 13, 40)], ids=str)
@pytest.mark.parametrize("flow_scale", [0.7, 4.0, 200.0])
def test_agrees_with_grid_sample(padding_mode, dtype, shape, flow_scale):
    B, C, H, W = shape
    x = torch.randn(*shape, dtype=dtype)
    flow = flow_scale * torch.randn(B, 2, H, W, dtype=dtype)
    assert_close(epc_ops.warp(x, flow, padding_mode)[0], grid_sample_warp(x, flow, padding_mode))
    for _, variant in strided_variants(x):
        assert_close(epc_ops.warp(variant, flow, padding_mode)[0], grid_sample_warp(x, flow, padding_mode))


@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
def test_gradients_agree_with_grid_sample(padding_mode):
    x = torch.randn(2, 3, 8, 10, dtype=torch.float64, requires_grad=True)
    flow = (3 * torch.randn(2, 2, 8, 10, dtype=torch.float64)).requires_grad_()
    seed = torch.randn(2, 3, 8, 10, dtype=torch.float64)
    ours = torch.autograd.grad(epc_ops.warp(x, flow, padding_mode)[0], (x, flow), seed)
    theirs = torch.autograd.grad(grid_sample_warp(x, flow, padding_mode), (x, flow), seed)
    for a, b in zip(ours, theirs):
        assert_close(a, b)


@pytest.mark.parametrize("shape", [(1, 1, 1, 5), (1, 2, 5, 1), (1, 1, 1, 1)], ids=str)
def test_single_row_column_or_pixel(shape):
    # grid_sample's normalised coordinates cannot move along a size-1 axis (every
    # coordinate maps to index 0), so that flow component is 0 for the comparison;
    # test_ops_common compares arbitrary flows on such shapes with the reference.
    B, C, H, W = shape
    x = torch.randn(*shape, dtype=torch.float64)
    flow = torch.randn(B, 2, H, W, dtype=torch.float64)
    flow[:, 0] *= W > 1
    flow[:, 1] *= H > 1
    for mode in ("zeros", "border"):
        assert_close(epc_ops.warp(x, flow, mode)[0], grid_sample_warp(x, flow, mode))


def test_valid_marks_sample_points_inside_the_image():
    x = torch.randn(1, 2, 4, 5)
    flow = torch.zeros(1, 2, 4, 5)
    flow[0, 0, 0, 0] = -0.01   # just left of the image
    flow[0, 0, 0, 4] = 0.0     # exactly on the right border: inside
    flow[0, 1, 3, 2] = 0.5     # below the last row
    _, valid = epc_ops.warp(x, flow)
    expected = torch.ones(1, 1, 4, 5)
    expected[0, 0, 0, 0] = 0
    expected[0, 0, 3, 2] = 0
    assert torch.equal(valid, expected)
    assert not valid.requires_grad


@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e30, -1e38])
def test_non_finite_and_huge_flow(padding_mode, bad):
    x = torch.randn(1, 3, 5, 6, dtype=torch.float64, requires_grad=True)
    flow = torch.randn(1, 2, 5, 6, dtype=torch.float64)
    flow[0, 0, 2, 3] = bad
    flow.requires_grad_()
    warped, valid = epc_ops.warp(x, flow, padding_mode)
    assert valid[0, 0, 2, 3] == 0
    if not math.isfinite(bad) or padding_mode == "zeros":
        assert torch.all(warped[0, :, 2, 3] == 0)
    assert torch.isfinite(warped).all()
    gx, gf = torch.autograd.grad(warped.sum(), (x, flow))
    assert torch.isfinite(gx).all() and torch.isfinite(gf).all()
    if math.isfinite(bad) and padding_mode == "border":
        assert gf[0, 0, 2, 3] == 0   # u clamped to the border; v still moves the sample
    else:
        assert torch.all(gf[0, :, 2, 3] == 0)


def test_integer_shift_is_exact():
    x = torch.arange(30.0).view(1, 1, 5, 6)
    flow = torch.zeros(1, 2, 5, 6)
    flow[:, 0], flow[:, 1] = 2.0, -1.0
    warped, valid = epc_ops.warp(x, flow)
    assert torch.equal(warped[0, 0, 1:, :4], x[0, 0, :-1, 2:])
    assert torch.all(warped[0, 0, 0] == 0) and torch.all(valid[0, 0, :, 4:] == 0)


@pytest.mark.parametrize("tiny", [-1e-30, -1e-8, 1e-30])
def test_tiny_flows_take_the_right_corners(tiny):
    # j + tiny rounds to j in float32 arithmetic such as j + 2; the floor must still see
    # the sign of the fraction (regression: a truncation-based floor got it wrong).
    x = torch.randn(1, 1, 4, 5)
    flow = torch.full((1, 2, 4, 5), tiny).requires_grad_()
    flow_ref = flow.detach().clone().requires_grad_()
    warped = epc_ops.warp(x, flow)[0]
    expected = epc_ops.reference.warp(x, flow_ref)[0]
    assert_close(warped, expected)
    seed = torch.randn_like(warped)
    assert_close(torch.autograd.grad(warped, flow, seed)[0], torch.autograd.grad(expected, flow_ref, seed)[0])
