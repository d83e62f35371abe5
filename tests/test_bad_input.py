"""Bad arguments raise an error naming the argument and what was expected."""
import pytest
import torch

import epc_ops

x = torch.randn(2, 3, 5, 6)
flow = torch.randn(2, 2, 5, 6)
depth = torch.rand(2, 1, 5, 6) + 1
K = torch.eye(3).repeat(2, 1, 1)
T = torch.eye(4).repeat(2, 1, 1)

CASES = [
    # (call, exception, words the message must contain)
    (lambda: epc_ops.warp(x[0], flow), ValueError, ["'x'", "(B, C, H, W)"]),
    (lambda: epc_ops.warp(x, flow[0]), ValueError, ["'flow'", "(B, 2, H, W)"]),
    (lambda: epc_ops.warp(x, flow[:1]), ValueError, ["'flow'", "batch size"]),
    (lambda: epc_ops.warp(x, flow[..., :4]), ValueError, ["'flow'", "spatial size"]),
    (lambda: epc_ops.warp(x, torch.randn(2, 3, 5, 6)), ValueError, ["'flow'", "exactly 2 channels"]),
    (lambda: epc_ops.warp(x.long(), flow), TypeError, ["'x'", "floating-point", "torch.int64"]),
    (lambda: epc_ops.warp(x, flow.double()), TypeError, ["'x'", "'flow'", "same dtype"]),
    (lambda: epc_ops.warp(x, flow.to("meta")), ValueError, ["'x'", "'flow'", "same device"]),
    (lambda: epc_ops.warp(x, flow, "reflect"), ValueError, ["'padding_mode'", "zeros", "border"]),
    (lambda: epc_ops.warp(x.numpy(), flow), TypeError, ["'x'", "torch.Tensor"]),
    (lambda: epc_ops.splat(x, flow.int()), TypeError, ["'flow'", "floating-point"]),
    (lambda: epc_ops.splat(x[:, :, :4], flow), ValueError, ["'flow'", "'values'"]),
    (lambda: epc_ops.visibility(flow[0]), ValueError, ["'flow_backward'", "(B, 2, H, W)"]),
    (lambda: epc_ops.cost_volume(x, x[:, :2]), ValueError, ["'f1'", "'f2'", "same shape"]),
    (lambda: epc_ops.cost_volume(x, x, -1), ValueError, ["'max_displacement'", ">= 0"]),
    (lambda: epc_ops.cost_volume(x, x, 2.5), TypeError, ["'max_displacement'", "int"]),
    (lambda: epc_ops.cost_volume(x, x.double()), TypeError, ["'f1'", "'f2'", "same dtype"]),
    (lambda: epc_ops.rigid_flow(x, K, T), ValueError, ["'depth'", "(B, 1, H, W)"]),
    (lambda: epc_ops.rigid_flow(depth, K[:, :2], T), ValueError, ["'K'", "(B, 3, 3)"]),
    (lambda: epc_ops.rigid_flow(depth, K[:1], T), ValueError, ["'K'", "B = 2"]),
    (lambda: epc_ops.rigid_flow(depth, K, T[:, :, :3]), ValueError, ["'T'", "(B, 3, 4) or (B, 4, 4)"]),
    (lambda: epc_ops.rigid_flow(depth, K, T[0]), ValueError, ["'T'"]),
    (lambda: epc_ops.rigid_flow(depth, K.double(), T), TypeError, ["'depth'", "'K'", "same dtype"]),
    (lambda: epc_ops.structural_cost(x[0], x[0]), ValueError, ["'image'", "(B, C, H, W)"]),
    (lambda: epc_ops.structural_cost(x, x[:, :2]), ValueError, ["'image'", "'synthesized'", "same shape"]),
    (lambda: epc_ops.structural_cost(x, x.double()), TypeError, ["'image'", "'synthesized'", "same dtype"]),
    (lambda: epc_ops.structural_cost(x, x, "0.85"), TypeError, ["'beta'", "float"]),
]


@pytest.mark.parametrize("call, error, words", CASES)
def test_public_functions_name_the_argument(call, error, words):
    with pytest.raises(error) as info:
        call()
    for word in words:
        assert word in str(info.value), (word, str(info.value))


RAW_CASES = [
    # The C++ kernels check too, for callers of torch.ops.epc.* directly.
    (lambda: torch.ops.epc.warp(x, flow[:, :1], "zeros"), ["'flow'", "2 channels"]),
    (lambda: torch.ops.epc.warp(x, flow, "wrap"), ["'padding_mode'"]),
    (lambda: torch.ops.epc.warp(x.long(), flow, "zeros"), ["'x'", "float32 or float64"]),
    (lambda: torch.ops.epc.splat(x, flow.double()), ["same dtype"]),
    (lambda: torch.ops.epc.cost_volume(x, x, -2), ["'max_displacement'"]),
    (lambda: torch.ops.epc.cost_volume(x, x[:1], 4), ["same shape"]),
    (lambda: torch.ops.epc.rigid_flow(depth, K, T[:, :2], 1e-3), ["'T'"]),
    (lambda: torch.ops.epc.warp_backward(x[:1], x, flow, "zeros", True, True), ["'grad_y'"]),
    (lambda: torch.ops.epc.cost_volume_backward(x, x, x, 4, True, True), ["'grad_out'"]),
    (lambda: torch.ops.epc.structural_cost(x, x[:1], 0.85), ["'synthesized'", "shape"]),
    (lambda: torch.ops.epc.structural_cost(x.int(), x.int(), 0.85), ["'image'", "float32 or float64"]),
    (lambda: torch.ops.epc.structural_cost_backward(x, x, x, 0.85, True, True), ["'grad'"]),
]


@pytest.mark.parametrize("call, words", RAW_CASES)
def test_raw_operators_check_their_arguments(call, words):
    with pytest.raises(RuntimeError) as info:
        call()
    for word in words:
        assert word in str(info.value), (word, str(info.value))
