"""No leaks: 10,000 forward+backward calls of each operator leave the resident memory flat.

The growth is measured after 1,000 warm-up calls (the allocator's free lists and autograd's
buffers reach their steady size there), with one thread: at::parallel_for then runs the same
chunk code inline, and the test is not slowed by the OpenMP barriers of a loaded machine.
Measured on the 2-core machine kind: 0 to 0.41 MiB over 10,000 calls (cost_volume d = 5 the
most); the bar is 2 MiB. Leaking the smallest thing an operator allocates, one one-element
tensor per call, grows it by 5.3 MiB, which test_the_measurement_sees_a_one_tensor_leak checks
is caught.
"""
import os

import pytest
import torch

from op_specs import SPEC_IDS, SPECS, differentiable_outputs

CALLS = 10_000
WARM_UP = 1_000
TOLERANCE_BYTES = 2 << 20

def _under_address_sanitizer():
    with open("/proc/self/maps") as f:
        return "libasan" in f.read()


pytestmark = pytest.mark.skipif(
    _under_address_sanitizer(),
    reason="under AddressSanitizer freed memory is held in quarantine: resident memory grows by design")


def resident_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def forward_backward(spec, leaves, seeds):
    outs = differentiable_outputs(spec, spec.call(*leaves))
    torch.autograd.backward(outs, seeds)
    for leaf in leaves:
        leaf.grad = None
    return outs


def growth(spec, keep=None):
    """Resident-memory growth over CALLS calls after WARM_UP calls, on small inputs
    (B, C, H, W) = (2, 3, 8, 12); `keep` (a list) gets a one-element tensor of every call."""
    args = spec.make(2, 3, 8, 12, torch.float32)
    leaves = [a.detach().clone().requires_grad_(i in spec.differentiable) for i, a in enumerate(args)]
    seeds = [torch.randn_like(o) for o in differentiable_outputs(spec, spec.call(*leaves))]
    for _ in range(WARM_UP):
        forward_backward(spec, leaves, seeds)
    before = resident_bytes()
    for _ in range(CALLS):
        outs = forward_backward(spec, leaves, seeds)
        if keep is not None:
            keep.append(outs[0].detach().flatten()[:1].clone())
    return resident_bytes() - before


@pytest.mark.parametrize("spec", SPECS, ids=SPEC_IDS)
def test_10000_calls_leave_resident_memory_flat(spec, threads):
    threads(1)
    grown = growth(spec)
    assert grown < TOLERANCE_BYTES, f"{spec.name}: resident memory grew by {grown / 2**20:.2f} MiB over {CALLS} calls"


def test_the_measurement_sees_a_one_tensor_leak(threads):
    threads(1)
    kept = []
    grown = growth(SPECS[0], keep=kept)
    assert grown > TOLERANCE_BYTES, f"keeping {len(kept)} tensors grew the memory by only {grown / 2**20:.2f} MiB"
