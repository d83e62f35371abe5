"""epc_ops.structural_cost: the SSIM + L1 matching cost of the view-synthesis losses. The generic
properties (reference agreement, gradcheck, opcheck, layouts, fuzzing) are in test_ops_common."""
import math

import numpy as np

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


def test_no_channels_is_a_mean_over_nothing():
    # As the reference's mean over an empty channel axis: NaN everywhere, never stale memory.
    x = torch.rand(2, 0, 5, 6)
    cost = epc_ops.structural_cost(x, x)
    assert cost.shape == (2, 1, 5, 6) and torch.isnan(cost).all()
    assert torch.isnan(reference.structural_cost(x, x)).all()


def test_gradient_only_where_asked():
    x, y = torch.rand(1, 2, 5, 6), torch.rand(1, 2, 5, 6)
    g = torch.rand(1, 1, 5, 6)
    grad_x, grad_y = torch.ops.epc.structural_cost_backward(g, x, y, 0.85, False, True)
    assert grad_x.numel() == 0 and grad_y.shape == y.shape
    both = torch.ops.epc.structural_cost_backward(g, x, y, 0.85, True, True)
    assert torch.equal(both[1], grad_y)


def _numpy_structural_cost(x, y, beta):
    """Independent float64 computation, window by window: monodepth2's form,
    (1 - beta) |x - y| + beta clamp((1 - SSIM) / 2, 0, 1), mean over channels."""
    C, H, W = x.shape
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1)), mode="reflect")
    yp = np.pad(y, ((0, 0), (1, 1), (1, 1)), mode="reflect")
    cost = np.zeros((C, H, W))
    for c in range(C):
        for i in range(H):
            for j in range(W):
                a, b = xp[c, i:i + 3, j:j + 3].ravel(), yp[c, i:i + 3, j:j + 3].ravel()
                ma, mb = a.mean(), b.mean()
                va, vb, cov = (a * a).mean() - ma ** 2, (b * b).mean() - mb ** 2, (a * b).mean() - ma * mb
                s = ((2 * ma * mb + 1e-4) * (2 * cov + 9e-4)) / ((ma ** 2 + mb ** 2 + 1e-4) * (va + vb + 9e-4))
                cost[c, i, j] = (1 - beta) * abs(x[c, i, j] - y[c, i, j]) + beta * min(max((1 - s) / 2, 0), 1)
    return cost.mean(0)


def test_anti_correlated_windows_cost_more_than_half_and_keep_their_gradient():
    # y = 1 - x: every window's covariance is minus its variance, so SSIM < 0 there (down to
    # about -1 on this noise). The cost's SSIM part is (1 - SSIM) / 2 > 1/2, not capped at 1/2,
    # and its gradient is not zero (a clamp of SSIM itself to [0, 1] would give both).
    gen = torch.Generator().manual_seed(3)
    x = torch.rand(1, 2, 5, 6, dtype=torch.float64, generator=gen)
    y = 1 - x
    beta = 1.0   # the SSIM part alone
    expected = _numpy_structural_cost(x[0].numpy(), y[0].numpy(), beta)
    assert expected.min() > 0.5 + 0.1   # every window is well below SSIM = 0
    yg = y.clone().requires_grad_()
    cost = epc_ops.structural_cost(x, yg, beta)
    np.testing.assert_allclose(cost[0, 0].detach().numpy(), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(reference.structural_cost(x, y, beta)[0, 0].numpy(), expected, rtol=1e-12, atol=1e-12)
    grad, = torch.autograd.grad(cost.sum(), yg)
    assert grad.abs().min() > 1e-3
    # The gradient is the numpy cost's: central differences at a few pixels.
    for c, i, j in [(0, 0, 0), (1, 2, 3), (0, 4, 5)]:
        h = 1e-6
        plus, minus = y[0].numpy().copy(), y[0].numpy().copy()
        plus[c, i, j] += h
        minus[c, i, j] -= h
        numeric = (_numpy_structural_cost(x[0].numpy(), plus, beta).sum()
                   - _numpy_structural_cost(x[0].numpy(), minus, beta).sum()) / (2 * h)
        assert abs(grad[0, c, i, j].item() - numeric) < 1e-6 * max(1.0, abs(numeric))


def test_ssim_part_matches_numpy_on_misregistered_noise():
    # A noise texture shifted by 2 px: uncorrelated windows, SSIM of both signs.
    gen = torch.Generator().manual_seed(5)
    texture = torch.rand(1, 3, 9, 14, dtype=torch.float64, generator=gen)
    x, y = texture[..., 2:], texture[..., :-2]
    expected = _numpy_structural_cost(x[0].numpy(), y[0].numpy(), 0.85)
    assert (_numpy_structural_cost(x[0].numpy(), y[0].numpy(), 1.0) > 0.5).any()   # some windows have SSIM < 0
    np.testing.assert_allclose(epc_ops.structural_cost(x, y)[0, 0].numpy(), expected, rtol=1e-12, atol=1e-12)
    # float32 in, float32 out, within float32 rounding of the float64 answer.
    np.testing.assert_allclose(epc_ops.structural_cost(x.float(), y.float())[0, 0].numpy(), expected,
                               rtol=1e-6, atol=1e-6)
