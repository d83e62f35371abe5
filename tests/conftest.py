"""Helpers shared by the operator tests."""
import os

import pytest
import torch

SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared")

# Agreement bars of the operators against their references: 1e-5 in float32, 1e-10 in float64.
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


# Memory layouts of the fuzz test. The first five keep the values of the tensor they are
# given; "expanded" and "overlapping" make several elements share memory, so they change
# the values (each element shows whatever its memory holds).
LAYOUTS = ("contiguous", "channels_last", "transposed", "permuted", "sliced", "expanded", "overlapping")


def layout_view(t, layout, generator, free_values=True):
    """(base, view_of): `base` a contiguous tensor and `view_of(base)` a view of t's shape in
    `layout`. Making `base` the autograd leaf differentiates through the view, so the
    gradient of an operator is tested with strided inputs too (clone() would make a
    non-dense view contiguous again).

    - channels_last, transposed, permuted: the same values with the dimensions stored in
      another order (NHWC; the last two swapped; a random order);
    - sliced: every second element of every dimension of a larger buffer;
    - expanded: random dimensions (only the batch one unless free_values) of stride 0,
      repeating index 0;
    - overlapping (4-D and free_values only): as_strided with strides smaller than the
      contiguous ones, so that neighbouring rows, planes and batch items share memory.
    Value-changing layouts that are not allowed fall back to contiguous."""
    dims = t.dim()

    def permuted(order):
        inverse = [order.index(d) for d in range(dims)]
        return t.permute(order).contiguous(), lambda b: b.permute(inverse)

    if layout == "channels_last" and dims == 4:
        return permuted([0, 2, 3, 1])
    if layout == "transposed":
        return permuted(list(range(dims - 2)) + [dims - 1, dims - 2])
    if layout == "permuted":
        return permuted(torch.randperm(dims, generator=generator).tolist())
    if layout == "sliced":
        base = torch.zeros([2 * n + 1 for n in t.shape], dtype=t.dtype)
        index = (slice(1, None, 2),) * dims
        base[index] = t
        return base, lambda b: b[index]
    if layout == "expanded":
        candidates = list(range(dims)) if free_values else [0]
        chosen = [d for d in candidates if torch.rand((), generator=generator) < 0.5] or candidates[:1]
        base = t.narrow(chosen[0], 0, min(1, t.shape[chosen[0]]))
        for d in chosen[1:]:
            base = base.narrow(d, 0, min(1, t.shape[d]))
        shape = t.shape
        return base.contiguous(), lambda b: b.expand(shape)
    if layout == "overlapping" and free_values and dims == 4 and t.numel() > 0:
        strides = [1]
        for d in range(dims - 1, 0, -1):   # each stride in [1, the contiguous stride]
            contiguous = strides[0] * t.shape[d]
            strides.insert(0, int(torch.randint(1, max(contiguous, 1) + 1, (), generator=generator)))
        size = 1 + sum((n - 1) * s for n, s in zip(t.shape, strides))
        flat = t.flatten()
        base = flat.repeat(-(-size // flat.numel()))[:size].contiguous()
        shape = t.shape
        return base, lambda b: b.as_strided(shape, strides)
    return t.clone(), lambda b: b


def fractional_flow(B, H, W, dtype, span=3, generator=None):
    """Flow whose sample points p + flow stay 0.2..0.8 px away from integers (bilinear kinks)."""
    whole = torch.randint(-span, span + 1, (B, 2, H, W), generator=generator).to(dtype)
    frac = 0.2 + 0.6 * torch.rand(B, 2, H, W, generator=generator, dtype=dtype)
    return whole + frac


# How many tests the run collected (tests/test_docs.py checks the count the docs state).
COLLECTED = pytest.StashKey[int]()


def pytest_collection_modifyitems(config, items):
    config.stash[COLLECTED] = len(items)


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
