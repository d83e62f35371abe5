"""No leaks: 10,000 forward+backward calls of each operator leave the resident memory flat.

The measurement runs in a fresh interpreter (this file's measure_all()): in the test
process, the memory that earlier tests freed but the allocator kept would absorb a leak
unseen. For each operator configuration: 1,000 warm-up calls (the allocator's free lists and
autograd's buffers reach their steady size), malloc_trim, the resident set size
(/proc/self/statm), 10,000 calls, malloc_trim, the resident set size again. One thread:
at::parallel_for then runs the same chunk code inline, and the test is not slowed by the
OpenMP barriers of a loaded machine.

Measured on a 2-core Intel Xeon (three runs): 0 to 0.14 MiB of growth over 10,000 calls
(rigid flow and warp the most); the bar is 2 MiB. Leaking the smallest thing an operator
allocates, one one-element tensor per call (about 470 bytes with its bookkeeping), grows it
by 4.5-4.6 MiB, and test_the_measurement_sees_a_one_tensor_leak checks that this is caught.
"""
import ctypes
import json
import os
import subprocess
import sys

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
    """The resident set size, after returning the allocator's free pages to the system."""
    ctypes.CDLL("libc.so.6").malloc_trim(0)
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def forward_backward(spec, leaves, seeds):
    outs = differentiable_outputs(spec, spec.call(*leaves))
    torch.autograd.backward(outs, seeds)
    for leaf in leaves:
        leaf.grad = None
    return outs


def growth(spec, leak=False):
    """Resident-memory growth over CALLS calls after WARM_UP calls, on small inputs
    (B, C, H, W) = (2, 3, 8, 12); leak: keep a one-element tensor of every call."""
    args = spec.make(2, 3, 8, 12, torch.float32)
    leaves = [a.detach().clone().requires_grad_(i in spec.differentiable) for i, a in enumerate(args)]
    seeds = [torch.randn_like(o) for o in differentiable_outputs(spec, spec.call(*leaves))]
    for _ in range(WARM_UP):
        forward_backward(spec, leaves, seeds)
    kept = []
    before = resident_bytes()
    for _ in range(CALLS):
        outs = forward_backward(spec, leaves, seeds)
        if leak:
            kept.append(outs[0].detach().flatten()[:1].clone())
    return resident_bytes() - before


def measure_all():
    """{operator configuration: growth in bytes, 'one_tensor_leak': the deliberate leak's}."""
    torch.manual_seed(0)
    torch.set_num_threads(1)
    result = {spec.name: growth(spec) for spec in SPECS}
    result["one_tensor_leak"] = growth(SPECS[0], leak=True)
    return result


@pytest.fixture(scope="module")
def measured():
    code = "import json, sys; sys.path[:0] = json.loads(sys.argv[1]); import test_ops_leaks as t; " \
           "print(json.dumps(t.measure_all()))"
    here = os.path.dirname(os.path.abspath(__file__))
    proc = subprocess.run([sys.executable, "-c", code, json.dumps([here] + sys.path)], capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1])


@pytest.mark.parametrize("name", SPEC_IDS)
def test_10000_calls_leave_resident_memory_flat(measured, name):
    grown = measured[name]
    assert grown < TOLERANCE_BYTES, f"{name}: resident memory grew by {grown / 2**20:.2f} MiB over {CALLS} calls"


def test_the_measurement_sees_a_one_tensor_leak(measured):
    grown = measured["one_tensor_leak"]
    assert grown > TOLERANCE_BYTES, f"keeping {CALLS} tensors grew the memory by only {grown / 2**20:.2f} MiB"
