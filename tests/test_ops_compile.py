"""torch.compile(fullgraph=True) traces every operator, forward and backward, through its fake
kernel and autograd registration: one graph, no break, and the eager result."""
import pytest
import torch

import epc_ops
from epc_ops import reference

from op_specs import camera, small_motion


def every_operator(x, y, flow, depth, K, T, ops=epc_ops):
    warped, valid = ops.warp(x, flow)
    bordered, _ = ops.warp(x, flow, "border")
    splatted = ops.splat(y, flow)
    volume = ops.cost_volume(x, y, 2)
    rigid, z = ops.rigid_flow(depth, K, T)
    cost = ops.structural_cost(x.sigmoid(), y.sigmoid())
    visible = ops.visibility(flow)
    return ((warped * valid).sum() + bordered.square().sum() + splatted.abs().sum() + volume.sum()
            + rigid.square().sum() + z.sum() + cost.sum() + (visible * warped).sum())


def inputs(dtype):
    gen = torch.Generator().manual_seed(0)
    B, C, H, W = 2, 3, 7, 9
    x = torch.randn(B, C, H, W, generator=gen, dtype=dtype)
    y = torch.randn(B, C, H, W, generator=gen, dtype=dtype)
    flow = 2 * torch.randn(B, 2, H, W, generator=gen, dtype=dtype)
    depth = 1 + torch.rand(B, 1, H, W, generator=gen, dtype=dtype)
    return [x, y, flow, depth, camera(B, H, W, dtype), small_motion(B, dtype)]


def value_and_grads(fn, args):
    leaves = [a.clone().requires_grad_() for a in args]
    value = fn(*leaves)
    return value.detach(), torch.autograd.grad(value, leaves)


@pytest.mark.parametrize("backend", ["aot_eager", pytest.param("inductor", marks=pytest.mark.slow)])
def test_compiled_operators_match_eager_without_graph_break(backend):
    torch._dynamo.reset()
    args = inputs(torch.float64)
    compiled = torch.compile(every_operator, backend=backend, fullgraph=True)   # a graph break raises
    value, grads = value_and_grads(compiled, args)
    eager_value, eager_grads = value_and_grads(every_operator, args)
    torch.testing.assert_close(value, eager_value, rtol=1e-12, atol=1e-12)
    for g, e in zip(grads, eager_grads):
        torch.testing.assert_close(g, e, rtol=1e-12, atol=1e-12)
    # And both are the pure-PyTorch references' (autograd through plain torch functions).
    ref_value, ref_grads = value_and_grads(lambda *a: every_operator(*a, ops=reference), args)
    torch.testing.assert_close(value, ref_value, rtol=1e-10, atol=1e-10)
    for g, r in zip(grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-10)
    assert all(g.abs().sum() > 0 for g in grads)


def test_compiled_graph_holds_the_operators_once():
    # One frame, one graph, and the epc operators in it (not run eagerly around a break).
    torch._dynamo.reset()
    from torch._dynamo.testing import CompileCounterWithBackend
    counter = CompileCounterWithBackend("aot_eager")
    compiled = torch.compile(every_operator, backend=counter, fullgraph=True)
    compiled(*inputs(torch.float32))
    assert counter.frame_count == 1
    names = {str(node.target) for node in counter.graphs[0].graph.nodes if node.op == "call_function"}
    for op in ["epc.warp", "epc.splat", "epc.cost_volume", "epc.rigid_flow", "epc.structural_cost"]:
        assert any(op in name for name in names), (op, names)
