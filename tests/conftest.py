"""Helpers shared by the operator tests."""
import os

import pytest
import torch

SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared")

# Agreement bars of the issues: 1e-5 in float32, 1e-10 in float64.
TOLERANCE = {torch.float32: 1e-5, torch.float64: 1e-10}


def assert_close(actual, expected, dtype=None, scale=1.0, equal_nan=True):
    """Elementwise |a - e| <= tol * max(1, |e|) * scale, NaNs where the reference has NaNs."""
    tol = TOLERANCE[dtype or expected.dtype] * scale
    torch.testing.assert_close(actual, expected, atol=tol, rtol=tol, equal_nan=equal_nan)


def strided_variants(t):
    """The same values as `t` (B, C, H, W) in non-contiguous layouts."""
    yield "channels_last", t.contiguous(memory_format=torch.channels_last)
    yield "transposed", t.transpose(2, 3).contiguous().transpose(2, 3)
    big = torch.zeros(*t.shape[:2], 2 * t.shape[2] + 1, 2 * t.shape[3] + 1, dtype=t.dtype)
    big[:, :, 1::2, 1::2] = t
    yield "sliced", big[:, :, 1::2, 1::2]


def fractional_flow(B, H, W, dtype, span=3, generator=None):
    """Flow whose sample points p + flow stay 0.2..0.8 px away from integers (bilinear kinks)."""
    whole = torch.randint(-span, span + 1, (B, 2, H, W), generator=generator).to(dtype)
    frac = 0.2 + 0.6 * torch.rand(B, 2, H, W, generator=generator, dtype=dtype)
    return whole + frac


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(1234)
    yield


@pytest.fixture
def threads():
    """Runs a block with a given number of torch threads, restoring the old count."""
    old = torch.get_num_threads()

    class Setter:
        def __call__(self, n):
            torch.set_num_threads(n)

    yield Setter()
    torch.set_num_threads(old)
