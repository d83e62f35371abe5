"""epc_ops.structural_cost: the SSIM + L1 matching cost of the view-synthesis losses. The generic
properties (reference agreement, gradcheck, opcheck, layouts, fuzzing) are in test_ops_common."""
import math

import pytest
import torch

import epc_ops
from epc_ops import reference


def test_identical_images_cost_nothing_and_pull_nowhere():
    x = torch.rand(2, 3, 9, 11, dtype=torch.float64, requires_grad=True)
    cost = epc_ops.structural_cost(x, x.detach())
    assert cost.abs().max() < 1e-12
    # SSIM is at its maximum 1 and |x - y| at its kink (gradient 0, as torch.abs): no pull.
    grad, = torch.autograd.grad(cost.sum(), x)
    assert grad.abs().max() < 1e-9


def test_single_pixel_window_is_the_closed_form():
    # H = W = 1: every tap of the 3x3 window is the pixel itself, so the variances are 0 and
    # SSIM = (2xy + C1) / (x^2 + y^2 + C1).
    x = torch.tensor([0.2, 0.7, 0.9], dtype=torch.float64).view(1, 3, 1, 1)
    y = torch.tensor([0.4, 0.1, 0.9], dtype=torch.float64).view(1, 3, 1, 1)
    ssim = (2 * x * y + reference.SSIM_C1) / (x * x + y * y + reference.SSIM_C1)
    expected = (0.15 * (x - y).abs() + 0.85 * (1 - ssim) / 2).mean(1, keepdim=True)
    torch.testing.assert_close(epc_ops.structural_cost(x, y), expected)


@pytest.mark.parametrize("beta", [0.0, 0.85, 1.0])
def test_beta_blends_l1_and_ssim(beta):
    x, y = torch.rand(1, 3, 6, 7, dtype=torch.float64), torch.rand(1, 3, 6, 7, dtype=torch.float64)
    l1 = (x - y).abs().mean(1, keepdim=True)
    dissimilarity = ((1 - reference.ssim(x, y)) / 2).mean(1, keepdim=True)
    torch.testing.assert_close(epc_ops.structural_cost(x, y, beta), (1 - beta) * l1 + beta * dissimilarity)


def test_a_nan_spoils_only_the_windows_that_hold_it():
    x = torch.rand(1, 3, 8, 9)
    y = torch.rand(1, 3, 8, 9).requires_grad_()
    bad = y.detach().clone()
    bad[0, 1, 4, 4] = math.nan
    bad.requires_grad_()
    cost = epc_ops.structural_cost(x, bad)
    spoiled = torch.zeros(8, 9, dtype=torch.bool)
    spoiled[3:6, 3:6] = True
    assert torch.isnan(cost[0, 0][spoiled]).all() and torch.isfinite(cost[0, 0][~spoiled]).all()
    torch.testing.assert_close(cost[0, 0][~spoiled], epc_ops.structural_cost(x, y)[0, 0][~spoiled].detach())
    # The gradient skips the spoiled windows: finite everywhere but at the NaN itself.
    grad, = torch.autograd.grad(cost[0, 0][~spoiled].sum(), bad)
    finite = torch.ones_like(grad, dtype=torch.bool)
    finite[0, 1, 4, 4] = False
    assert torch.isfinite(grad[finite]).all()


def test_gradient_only_where_asked():
    x, y = torch.rand(1, 2, 5, 6), torch.rand(1, 2, 5, 6)
    g = torch.rand(1, 1, 5, 6)
    grad_x, grad_y = torch.ops.epc.structural_cost_backward(g, x, y, 0.85, False, True)
    assert grad_x.numel() == 0 and grad_y.shape == y.shape
    both = torch.ops.epc.structural_cost_backward(g, x, y, 0.85, True, True)
    assert torch.equal(both[1], grad_y)
