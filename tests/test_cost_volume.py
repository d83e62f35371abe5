import pytest
import torch

import epc_ops


def explicit_cost_volume(f1, f2, d):
    """docs/operators.md's formula, one entry at a time."""
    B, C, H, W = f1.shape
    D = 2 * d + 1
    out = torch.zeros(B, D * D, H, W, dtype=f1.dtype)
    for dy in range(-d, d + 1):
        for dx in range(-d, d + 1):
            k = (dy + d) * D + (dx + d)
            for i in range(H):
                for j in range(W):
                    if 0 <= i + dy < H and 0 <= j + dx < W:
                        out[:, k, i, j] = (f1[:, :, i, j] * f2[:, :, i + dy, j + dx]).sum(1) / C
    return out


@pytest.mark.parametrize("d", [0, 1, 2, 4])
def test_matches_the_formula_and_its_index_order(d):
    f1 = torch.randn(2, 3, 5, 7, dtype=torch.float64)
    f2 = torch.randn(2, 3, 5, 7, dtype=torch.float64)
    torch.testing.assert_close(epc_ops.cost_volume(f1, f2, d), explicit_cost_volume(f1, f2, d))


def test_displacement_order_dy_outer_dx_inner():
    # f2 is f1 shifted by (dy, dx) = (1, -2): the peak sits at channel (1+4)*9 + (-2+4).
    f1 = torch.randn(1, 16, 12, 20)
    f2 = torch.zeros_like(f1)
    f2[:, :, 1:, :-2] = f1[:, :, :-1, 2:]
    cv = epc_ops.cost_volume(f1, f2, 4)
    assert cv.shape == (1, 81, 12, 20)
    peak = cv[0, :, 5, 10].argmax().item()
    assert peak == 5 * 9 + 2


def test_wide_rows_cross_simd_blocks():
    f1 = torch.randn(1, 5, 3, 53, dtype=torch.float64)
    f2 = torch.randn(1, 5, 3, 53, dtype=torch.float64)
    torch.testing.assert_close(epc_ops.cost_volume(f1, f2, 2), explicit_cost_volume(f1, f2, 2))
