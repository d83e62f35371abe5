"""One description per operator, so the generic tests (agreement with the
reference, gradcheck, opcheck, determinism, fuzzing) run over all of them."""
import math
from dataclasses import dataclass, field
from typing import Callable

import torch

import epc_ops
from epc_ops import reference

from conftest import fractional_flow


def camera(B, H, W, dtype):
    """KITTI-like intrinsics scaled to H x W (kept invertible for empty images)."""
    H, W = max(H, 1), max(W, 1)
    K = torch.tensor([[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1.0]], dtype=dtype)
    return K.expand(B, 3, 3).contiguous()


def small_motion(B, dtype, rows=4):
    """(B, rows, 4) rigid transforms: small rotations about every axis plus a translation."""
    angles = 0.05 * torch.randn(B, 3, dtype=dtype)
    cx, cy, cz = angles.cos().unbind(1)
    sx, sy, sz = angles.sin().unbind(1)
    one, zero = torch.ones_like(cx), torch.zeros_like(cx)
    Rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], 1).view(B, 3, 3)
    Ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], 1).view(B, 3, 3)
    Rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], 1).view(B, 3, 3)
    T = torch.eye(4, dtype=dtype).repeat(B, 1, 1)
    T[:, :3, :3] = Rx @ Ry @ Rz
    T[:, :3, 3] = 0.3 * torch.randn(B, 3, dtype=dtype)
    return T[:, :rows].contiguous()


@dataclass
class OpSpec:
    name: str
    fn: Callable                 # public epc_ops function
    ref: Callable                # epc_ops.reference function
    op: object                   # torch.ops.epc.<name>.default
    make: Callable               # (B, C, H, W, dtype) -> tensor args, smooth (gradcheck-safe)
    extra: tuple = ()            # trailing non-tensor args
    differentiable: tuple = (0, 1)  # indices of tensor args with gradients
    op_extra: tuple = field(default=None)  # trailing args of the raw torch.ops call
    max_magnitude: float = math.inf  # largest input scale the fuzz test tries (see structural_cost)

    def call(self, *tensors):
        return self.fn(*tensors, *self.extra)

    def call_ref(self, *tensors):
        return self.ref(*tensors, *self.extra)

    def call_op(self, *tensors):
        return self.op(*tensors, *(self.extra if self.op_extra is None else self.op_extra))


def _warp_inputs(B, C, H, W, dtype):
    return [torch.randn(B, C, H, W, dtype=dtype), fractional_flow(B, H, W, dtype)]


def _cost_inputs(B, C, H, W, dtype):
    return [torch.randn(B, C, H, W, dtype=dtype), torch.randn(B, C, H, W, dtype=dtype)]


def _image_pair(B, C, H, W, dtype):
    return [torch.rand(B, C, H, W, dtype=dtype), torch.rand(B, C, H, W, dtype=dtype)]


def _rigid_inputs(B, C, H, W, dtype):
    depth = 1 + 2 * torch.rand(B, 1, H, W, dtype=dtype)
    return [depth, camera(B, H, W, dtype), small_motion(B, dtype)]


SPECS = [
    OpSpec("warp_zeros", epc_ops.warp, reference.warp, torch.ops.epc.warp.default, _warp_inputs,
           extra=("zeros",)),
    OpSpec("warp_border", epc_ops.warp, reference.warp, torch.ops.epc.warp.default, _warp_inputs,
           extra=("border",)),
    OpSpec("splat", epc_ops.splat, reference.splat, torch.ops.epc.splat.default, _warp_inputs),
    OpSpec("cost_volume_d4", epc_ops.cost_volume, reference.cost_volume, torch.ops.epc.cost_volume.default,
           _cost_inputs, extra=(4,)),
    OpSpec("cost_volume_d1", epc_ops.cost_volume, reference.cost_volume, torch.ops.epc.cost_volume.default,
           _cost_inputs, extra=(1,)),
    OpSpec("cost_volume_d5", epc_ops.cost_volume, reference.cost_volume, torch.ops.epc.cost_volume.default,
           _cost_inputs, extra=(5,)),
    OpSpec("rigid_flow", epc_ops.rigid_flow, reference.rigid_flow, torch.ops.epc.rigid_flow.default,
           _rigid_inputs, extra=(), differentiable=(0, 1, 2), op_extra=(reference.MIN_PROJECTED_DEPTH,)),
    # SSIM's stabilisers C1, C2 are sized for images in [0, 1]: at 1e6 a flat window's variance is
    # the difference of two 1e12 moments, which no implementation (the float64 reference included)
    # computes to 1e-9, so the fuzz test stops at 40 (NaN and inf are still tried).
    OpSpec("structural_cost", epc_ops.structural_cost, reference.structural_cost,
           torch.ops.epc.structural_cost.default, _image_pair, extra=(0.85,), max_magnitude=40.0),
]
SPEC_IDS = [s.name for s in SPECS]


def outputs(result):
    return result if isinstance(result, tuple) else (result,)


def differentiable_outputs(spec, result):
    """warp's second output (valid) carries no gradient."""
    outs = outputs(result)
    return outs[:1] if spec.name.startswith("warp") else outs


def adversarial(spec, B, C, H, W, dtype, magnitude, specials, generator, target=0):
    """Inputs whose image-like (B, *, H, W) argument number `target` (modulo their count:
    x or flow, values or flow, f1 or f2, the depth) is scaled by `magnitude` and, if
    `specials`, has NaN and +-inf at about a fifth of its entries."""
    args = spec.make(B, C, H, W, dtype)
    maps = [i for i, a in enumerate(args) if a.dim() == 4]
    index = maps[target % len(maps)]
    t = args[index] * magnitude
    if specials:
        mask = torch.rand(t.shape, generator=generator) < 0.2
        values = torch.tensor([math.nan, math.inf, -math.inf], dtype=dtype)
        t = torch.where(mask, values[torch.randint(0, 3, t.shape, generator=generator)], t)
    args[index] = t
    return args
