"""Public operators, with their autograd and fake (meta) registrations.

The C++ library (epc_ops._C) defines the schemas and CPU kernels of
torch.ops.epc.{warp, splat, cost_volume, rigid_flow, structural_cost} and of one backward
operator each. This module registers, for each operator:
  * a fake kernel, so that torch.compile / FakeTensor can trace it;
  * its autograd formula, calling the backward operator with need_* flags so
    that no gradient nobody asked for is computed (the warp's is registered in C++,
    csrc/warp.cpp: a Python formula's own cost was more than the kernels' at the coarse
    PWC-Net levels);
  * a refusal of double backward (the backward operators are not themselves
    differentiable), with a clear message instead of a silently wrong result.
The public functions check arguments, then run the C++ kernel for CPU tensors
or the pure-PyTorch reference (epc_ops.reference) on any other device.
bfloat16 and float16 CPU inputs are computed in float32 and cast back (the
kernels are float32/float64), so the operators can sit inside CPU autocast.
"""
import torch

from . import _checks, reference
from .reference import MIN_PROJECTED_DEPTH, SSIM_BETA

_REDUCED = (torch.bfloat16, torch.float16)


def _empty_unless(needed, like):
    """What the backward operators return for a gradient nobody asked for."""
    return like.new_empty(like.shape) if needed else like.new_empty(0)


def _none_unless(needed, grad):
    return grad if needed else None


def _refuse_double_backward(backward_op, op_name):
    def backward(ctx, *grads):
        raise RuntimeError(
            f"epc_ops.{op_name}: double backward (differentiating the gradient, e.g. "
            "create_graph=True followed by another backward) is not supported; use "
            f"epc_ops.reference.{op_name}, which autograd can differentiate twice."
        )

    torch.library.register_autograd(backward_op, backward, setup_context=lambda ctx, inputs, output: None)


def _register_two_tensor_op(name):
    """Fake kernel of the backward and autograd of an operator ``epc::name(a, b, scalar)`` whose backward
    operator is ``name_backward(grad, a, b, scalar, need_a, need_b) -> (grad_a, grad_b)``."""
    backward_op = getattr(torch.ops.epc, f"{name}_backward")

    @torch.library.register_fake(f"epc::{name}_backward")
    def _backward_fake(grad, a, b, scalar, need_a, need_b):
        return _empty_unless(need_a, a), _empty_unless(need_b, b)

    def setup(ctx, inputs, output):
        a, b, ctx.scalar = inputs
        ctx.save_for_backward(a, b)

    def backward(ctx, grad):
        a, b = ctx.saved_tensors
        need = ctx.needs_input_grad[:2]
        grads = backward_op(grad, a, b, ctx.scalar, *need)
        return (*(_none_unless(n, g) for n, g in zip(need, grads)), None)

    torch.library.register_autograd(f"epc::{name}", backward, setup_context=setup)
    _refuse_double_backward(f"epc::{name}_backward", name)


def _run_cpu(kernel, tensors, *args):
    """Runs a C++ kernel, computing bfloat16/float16 inputs in float32."""
    dtype = tensors[0].dtype
    if dtype in _REDUCED:
        out = kernel(*(t.float() for t in tensors), *args)
        return tuple(o.to(dtype) for o in out) if isinstance(out, tuple) else out.to(dtype)
    return kernel(*tensors, *args)


# --------------------------------------------------------------------------- warp

@torch.library.register_fake("epc::warp")
def _warp_fake(x, flow, padding_mode):
    return x.new_empty(x.shape), x.new_empty((x.shape[0], 1, *x.shape[2:]))


@torch.library.register_fake("epc::warp_backward")
def _warp_backward_fake(grad_y, x, flow, padding_mode, need_x, need_flow):
    return _empty_unless(need_x, x), _empty_unless(need_flow, flow)


# warp's autograd formula is registered in C++ (csrc/warp.cpp): it costs less per call.
_refuse_double_backward("epc::warp_backward", "warp")

PADDING_MODES = ("zeros", "border")


def warp(x, flow, padding_mode="zeros"):
    """Backward-warps ``x`` by ``flow`` with bilinear sampling.

    ``warped[b, c, i, j]`` is ``x[b, c]`` sampled at ``(j + flow[b, 0, i, j],
    i + flow[b, 1, i, j])``: pixel units, pixel centres at integers (the same
    as ``grid_sample(align_corners=True)`` after converting to normalised
    coordinates).

    Args:
        x: (B, C, H, W) image or features, float32 or float64.
        flow: (B, 2, H, W) displacement (u, v) in pixels, same dtype and device.
        padding_mode: ``"zeros"`` (corners outside the image contribute 0) or
            ``"border"`` (sample coordinates clamped to the image; the border
            itself counts as clamped, so the flow gradient is 0 there, as in
            grid_sample).

    Returns:
        ``(warped (B, C, H, W), valid (B, 1, H, W))``; ``valid`` is 1 where the
        sample point is inside ``[0, W-1] x [0, H-1]`` and 0 elsewhere, and
        carries no gradient. Where the flow is NaN or inf the output is 0,
        ``valid`` is 0 and the gradients are 0.

    Gradients flow to ``x`` and ``flow``. Double backward is refused with an
    error (use :func:`epc_ops.reference.warp` if you need it).

    Example:
        >>> import torch, epc_ops
        >>> x = torch.arange(12.).view(1, 1, 3, 4)
        >>> flow = torch.zeros(1, 2, 3, 4); flow[:, 0] = 1.0   # look one pixel right
        >>> warped, valid = epc_ops.warp(x, flow)
        >>> warped[0, 0, 0].tolist(), valid[0, 0, 0].tolist()
        ([1.0, 2.0, 3.0, 0.0], [1.0, 1.0, 1.0, 0.0])
    """
    op = "epc_ops.warp"
    _checks.tensor(op, "x", x, "(B, C, H, W)")
    _checks.flow_like(op, flow, x, "x")
    if padding_mode not in PADDING_MODES:
        raise ValueError(f"{op}: argument 'padding_mode' must be one of {PADDING_MODES}, got {padding_mode!r}")
    if x.device.type != "cpu":
        return reference.warp(x, flow, padding_mode)
    return _run_cpu(torch.ops.epc.warp, (x, flow), padding_mode)


# --------------------------------------------------------------------------- splat

@torch.library.register_fake("epc::splat")
def _splat_fake(values, flow):
    return values.new_empty(values.shape)


@torch.library.register_fake("epc::splat_backward")
def _splat_backward_fake(grad_out, values, flow, need_values, need_flow):
    return _empty_unless(need_values, values), _empty_unless(need_flow, flow)


def _splat_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _splat_backward(ctx, grad_out):
    values, flow = ctx.saved_tensors
    need_values, need_flow = ctx.needs_input_grad[:2]
    grad_values, grad_flow = torch.ops.epc.splat_backward(grad_out, values, flow, need_values, need_flow)
    return _none_unless(need_values, grad_values), _none_unless(need_flow, grad_flow)


torch.library.register_autograd("epc::splat", _splat_backward, setup_context=_splat_setup)
_refuse_double_backward("epc::splat_backward", "splat")


def splat(values, flow):
    """Forward-splats ``values`` along ``flow`` (summation splatting).

    Every source pixel ``p = (j, i)`` adds ``values[b, :, i, j]`` to the four
    pixels around ``p + flow[b, :, i, j]`` with bilinear weights. Corners
    outside the image are dropped, and so are pixels whose flow is NaN or inf.

    Args:
        values: (B, C, H, W), float32 or float64.
        flow: (B, 2, H, W) forward displacement (u, v) in pixels.

    Returns:
        (B, C, H, W) splatted sums. Gradients flow to ``values`` and ``flow``.
        Deterministic: the same bits for any thread count (each output plane
        is filled by one thread, in pixel order). Double backward is refused.

    Example:
        >>> import torch, epc_ops
        >>> flow = torch.zeros(1, 2, 1, 3); flow[:, 0] = 0.5   # half a pixel right
        >>> epc_ops.splat(torch.ones(1, 1, 1, 3), flow)[0, 0, 0].tolist()
        [0.5, 1.0, 1.0]
    """
    op = "epc_ops.splat"
    _checks.tensor(op, "values", values, "(B, C, H, W)")
    _checks.flow_like(op, flow, values, "values")
    if values.device.type != "cpu":
        return reference.splat(values, flow)
    return _run_cpu(torch.ops.epc.splat, (values, flow))


def visibility(flow_backward):
    """The soft visibility mask V of EPC++: ``clamp(splat(1, flow_backward), 0, 1)``.

    Args:
        flow_backward: (B, 2, H, W) flow F_{s->t} from the source frame to the
            target frame, in pixels.

    Returns:
        (B, 1, H, W) in [0, 1]: about 1 on target pixels that some source pixel
        lands on, 0 on pixels occluded in (or outside) the source. It carries
        no gradient (every peer implementation stops the gradient through the
        mask).

    Example:
        >>> import torch, epc_ops
        >>> flow = torch.zeros(1, 2, 2, 4); flow[:, 0] = 1.0   # everything moves right
        >>> epc_ops.visibility(flow)[0, 0, 0].tolist()         # nothing lands on column 0
        [0.0, 1.0, 1.0, 1.0]
    """
    _checks.tensor("epc_ops.visibility", "flow_backward", flow_backward, "(B, 2, H, W)")
    with torch.no_grad():
        ones = flow_backward.new_ones(flow_backward.shape[0], 1, *flow_backward.shape[2:])
        return splat(ones, flow_backward.detach()).clamp_(0, 1)


# --------------------------------------------------------------------------- cost volume

@torch.library.register_fake("epc::cost_volume")
def _cost_volume_fake(f1, f2, max_displacement):
    D = 2 * max_displacement + 1
    return f1.new_empty((f1.shape[0], D * D, *f1.shape[2:]))


_register_two_tensor_op("cost_volume")


def cost_volume(f1, f2, max_displacement=4):
    """PWC-Net cost volume: mean over channels of ``f1`` times shifted ``f2``.

    ``out[b, (dy+d)(2d+1) + (dx+d), i, j] = mean_c f1[b,c,i,j] * f2[b,c,i+dy,j+dx]``
    for ``dy`` (outer) and ``dx`` (inner) from ``-d`` to ``d``, zero where
    ``(i+dy, j+dx)`` is outside. The same numbers as spatial-correlation-sampler
    with kernel_size=1, patch_size=2d+1, reshaped and divided by C.

    Args:
        f1, f2: (B, C, H, W) feature maps, float32 or float64.
        max_displacement: d >= 0 (PWC-Net uses 4).

    Returns:
        (B, (2d+1)^2, H, W). Gradients flow to ``f1`` and ``f2``; double
        backward is refused.

    Example:
        >>> import torch, epc_ops
        >>> f = torch.ones(1, 8, 5, 5)
        >>> cv = epc_ops.cost_volume(f, f, max_displacement=1)
        >>> tuple(cv.shape), cv[0, 4, 2, 2].item(), cv[0, 0, 0, 0].item()
        ((1, 9, 5, 5), 1.0, 0.0)
    """
    op = "epc_ops.cost_volume"
    _checks.tensor(op, "f1", f1, "(B, C, H, W)")
    _checks.tensor(op, "f2", f2, "(B, C, H, W)")
    if f1.shape != f2.shape:
        raise ValueError(f"{op}: arguments 'f1' and 'f2' must have the same shape, got {tuple(f1.shape)} and {tuple(f2.shape)}")
    _checks.same_dtype_and_device(op, [("f1", f1), ("f2", f2)])
    _checks.int_at_least(op, "max_displacement", max_displacement, 0)
    if f1.device.type != "cpu":
        return reference.cost_volume(f1, f2, max_displacement)
    return _run_cpu(torch.ops.epc.cost_volume, (f1, f2), max_displacement)


# --------------------------------------------------------------------------- rigid flow

@torch.library.register_fake("epc::rigid_flow")
def _rigid_flow_fake(depth, K, T, min_depth):
    B, _, H, W = depth.shape
    return depth.new_empty((B, 2, H, W)), depth.new_empty((B, 1, H, W))


@torch.library.register_fake("epc::rigid_flow_backward")
def _rigid_flow_backward_fake(grad_flow, grad_z, depth, K, T, min_depth, need_depth, need_K, need_T):
    return _empty_unless(need_depth, depth), _empty_unless(need_K, K), _empty_unless(need_T, T)


def _rigid_flow_setup(ctx, inputs, output):
    depth, K, T, ctx.min_depth = inputs
    ctx.save_for_backward(depth, K, T)


def _rigid_flow_backward(ctx, grad_flow, grad_z):
    depth, K, T = ctx.saved_tensors
    need = ctx.needs_input_grad[:3]
    B, _, H, W = depth.shape
    if grad_flow is None:
        grad_flow = depth.new_zeros(B, 2, H, W)
    if grad_z is None:
        grad_z = depth.new_zeros(B, 1, H, W)
    grads = torch.ops.epc.rigid_flow_backward(grad_flow, grad_z, depth, K, T, ctx.min_depth, *need)
    return (*(_none_unless(n, g) for n, g in zip(need, grads)), None)


torch.library.register_autograd("epc::rigid_flow", _rigid_flow_backward, setup_context=_rigid_flow_setup)
_refuse_double_backward("epc::rigid_flow_backward", "rigid_flow")


def rigid_flow(depth, K, T, min_depth=MIN_PROJECTED_DEPTH):
    """Rigid flow and projected depth of the target frame moved by ``T``.

    For every pixel p of the target view: ``X = T [D(p) K^-1 h(p)]``,
    ``(u, v, z) = K X``, ``z <- max(z, min_depth)``, ``p' = (u, v) / z``.

    Args:
        depth: (B, 1, H, W) target depth D_t, metres (or any consistent unit).
        K: (B, 3, 3) intrinsics in pixels of this resolution.
        T: (B, 3, 4) or (B, 4, 4) rigid transform T_{t->s} (target camera to
            source camera); only the top 3 rows are read.
        min_depth: lower clamp of the projected z (default 1e-3, as SfMLearner),
            which keeps points behind the camera finite. The gradient of z is
            0 where the clamp is active.

    Returns:
        ``(flow (B, 2, H, W), z (B, 1, H, W))``: ``flow = p' - p`` in pixels
        (the rigid flow p_st - p_t) and the clamped projected depth D^_s(p_st).
        Gradients flow to ``depth``, ``K`` and ``T``; double backward is refused.

    Example:
        >>> import torch, epc_ops
        >>> K = torch.tensor([[[100., 0, 2], [0, 100., 2], [0, 0, 1]]])
        >>> T = torch.eye(4)[None].clone(); T[0, 0, 3] = -0.1   # camera moves 0.1 right
        >>> flow, z = epc_ops.rigid_flow(torch.full((1, 1, 5, 5), 10.), K, T)
        >>> round(flow[0, 0, 2, 2].item(), 4), round(z[0, 0, 2, 2].item(), 4)
        (-1.0, 10.0)
    """
    op = "epc_ops.rigid_flow"
    _checks.tensor(op, "depth", depth, "(B, 1, H, W)")
    if depth.shape[1] != 1:
        raise ValueError(f"{op}: argument 'depth' must have shape (B, 1, H, W), got {tuple(depth.shape)}")
    _checks.tensor(op, "K", K, "(B, 3, 3)")
    _checks.tensor(op, "T", T, "(B, 3, 4) or (B, 4, 4)")
    B = depth.shape[0]
    if tuple(K.shape) != (B, 3, 3):
        raise ValueError(f"{op}: argument 'K' must have shape (B, 3, 3) with B = {B}, got {tuple(K.shape)}")
    if T.shape[0] != B or tuple(T.shape[1:]) not in ((3, 4), (4, 4)):
        raise ValueError(f"{op}: argument 'T' must have shape (B, 3, 4) or (B, 4, 4) with B = {B}, got {tuple(T.shape)}")
    _checks.same_dtype_and_device(op, [("depth", depth), ("K", K), ("T", T)])
    if depth.device.type != "cpu":
        return reference.rigid_flow(depth, K, T, min_depth)
    return _run_cpu(torch.ops.epc.rigid_flow, (depth, K, T), float(min_depth))


# --------------------------------------------------------------------------- structural cost

@torch.library.register_fake("epc::structural_cost")
def _structural_cost_fake(image, synthesized, beta):
    return image.new_empty((image.shape[0], 1, *image.shape[2:]))


_register_two_tensor_op("structural_cost")


def structural_cost(image, synthesized, beta=SSIM_BETA):
    """The structural matching cost of EPC++ per pixel, mean over channels:
    ``(1 - beta) |image - synthesized| + beta clamp((1 - SSIM(image, synthesized)) / 2, 0, 1)``.

    SSIM over 3x3 windows of the reflection-padded planes (a size-1 axis repeats its
    only entry), ``C1 = 0.01^2``, ``C2 = 0.03^2`` (images in [0, 1]). The clamp is
    monodepth2's: SSIM lies in [-1, 1] up to rounding, so an anti-correlated window
    (SSIM < 0) costs more than 1/2 of beta and keeps its gradient; the gradient is zero
    only where ``(1 - SSIM) / 2`` leaves [0, 1] (as ``torch.clamp``'s).

    Args:
        image, synthesized: (B, C, H, W), the same shape, dtype and device.
        beta: weight of the SSIM part (the paper's 0.85).

    Returns:
        (B, 1, H, W). Gradients flow to both inputs; double backward is refused.

    Example:
        >>> import torch, epc_ops
        >>> x = torch.rand(1, 3, 4, 5)
        >>> epc_ops.structural_cost(x, x).abs().max().item() < 1e-6
        True
    """
    op = "epc_ops.structural_cost"
    _checks.tensor(op, "image", image, "(B, C, H, W)")
    _checks.tensor(op, "synthesized", synthesized, "(B, C, H, W)")
    if image.shape != synthesized.shape:
        raise ValueError(f"{op}: arguments 'image' and 'synthesized' must have the same shape, "
                         f"got {tuple(image.shape)} and {tuple(synthesized.shape)}")
    _checks.same_dtype_and_device(op, [("image", image), ("synthesized", synthesized)])
    if isinstance(beta, bool) or not isinstance(beta, (int, float)):
        raise TypeError(f"{op}: argument 'beta' must be a float, got {type(beta).__name__}")
    if image.device.type != "cpu":
        return reference.structural_cost(image, synthesized, beta)
    return _run_cpu(torch.ops.epc.structural_cost, (image, synthesized), float(beta))
