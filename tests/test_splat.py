import math

import pytest
import torch

import epc_ops
from epc_ops import reference


def test_splatting_conserves_mass_inside_the_image():
    values = torch.rand(2, 3, 12, 14, dtype=torch.float64)
    flow = 0.4 * torch.randn(2, 2, 12, 14, dtype=torch.float64)
    flow[..., :2, :] = flow[..., -2:, :] = 0   # rows and columns near the edge stay put
    flow[..., :, :2] = flow[..., :, -2:] = 0
    out = epc_ops.splat(values, flow)
    torch.testing.assert_close(out.sum((2, 3)), values.sum((2, 3)))


def test_targets_outside_and_non_finite_flow_are_dropped():
    values = torch.ones(1, 1, 3, 4)
    flow = torch.zeros(1, 2, 3, 4)
    flow[0, 0, 0, 0] = -5.0       # leaves the image
    flow[0, 0, 1, 1] = math.nan   # dropped
    flow[0, 1, 2, 2] = math.inf   # dropped
    flow[0, 0, 2, 3] = 1e30       # far away: dropped, no overflow
    out = epc_ops.splat(values, flow)
    expected = torch.ones(1, 1, 3, 4)
    expected[0, 0, 0, 0] = expected[0, 0, 1, 1] = expected[0, 0, 2, 2] = expected[0, 0, 2, 3] = 0
    assert torch.equal(out, expected)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_corners_at_the_image_edges_by_hand(dtype):
    # Sample points whose pair of corners straddles the left or right edge (x0 = -1, x0 = W - 1) or
    # the top and bottom rows, in two SIMD blocks of a 37-wide row, and neighbours landing half
    # on each other; every other pixel leaves the image. Binary weights: the sums are exact.
    H, W = 2, 37
    values = torch.arange(1, H * W + 1, dtype=dtype).view(1, 1, H, W)
    flow = torch.zeros(1, 2, H, W, dtype=dtype)
    flow[0, 0] = -100.0
    moves = {(0, 0): (-0.5, 0.0), (1, 36): (0.25, 0.5), (0, 20): (-20.75, -0.5), (1, 17): (0.5, 0.0),
             (1, 18): (0.5, 0.0)}
    for (i, j), (u, v) in moves.items():
        flow[0, 0, i, j], flow[0, 1, i, j] = u, v
    val = lambda i, j: float(values[0, 0, i, j])
    expected = torch.zeros(1, 1, H, W, dtype=dtype)
    expected[0, 0, 0, 0] = 0.5 * val(0, 0) + 0.25 * 0.5 * val(0, 20)
    expected[0, 0, 1, 36] = 0.75 * 0.5 * val(1, 36)
    expected[0, 0, 1, 17] = 0.5 * val(1, 17)
    expected[0, 0, 1, 18] = 0.5 * val(1, 17) + 0.5 * val(1, 18)
    expected[0, 0, 1, 19] = 0.5 * val(1, 18)
    assert torch.equal(epc_ops.splat(values, flow), expected)


def test_splat_is_the_adjoint_of_warp():
    # <warp(x, f), y> == <x, splat(y, f)> for every x, y: warp's d/dx is splat.
    x = torch.randn(2, 3, 7, 8, dtype=torch.float64)
    y = torch.randn(2, 3, 7, 8, dtype=torch.float64)
    flow = 2 * torch.randn(2, 2, 7, 8, dtype=torch.float64)
    lhs = (epc_ops.warp(y, flow)[0] * x).sum()
    rhs = (y * epc_ops.splat(x, flow)).sum()
    torch.testing.assert_close(lhs, rhs)


def test_visibility_is_clamped_splat_of_ones_without_gradient():
    flow = (3 * torch.randn(2, 2, 9, 11)).requires_grad_()
    vis = epc_ops.visibility(flow)
    assert vis.shape == (2, 1, 9, 11) and not vis.requires_grad
    assert vis.min() >= 0 and vis.max() <= 1
    expected = epc_ops.splat(torch.ones(2, 1, 9, 11), flow.detach()).clamp(0, 1)
    assert torch.equal(vis, expected)
    torch.testing.assert_close(vis, reference.visibility(flow))


def test_visibility_marks_disoccluded_pixels():
    # The source moved 2 px right: target columns 0 and 1 receive nothing.
    flow = torch.zeros(1, 2, 4, 8)
    flow[:, 0] = 2.0
    vis = epc_ops.visibility(flow)
    assert torch.all(vis[..., :2] == 0) and torch.all(vis[..., 2:] == 1)
