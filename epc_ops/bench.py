"""Operator benchmark: ``python -m epc_ops.bench [--op NAME ...] [--repeats N]``.

For each operator and shape of ops.md it times, in this one process and after
warm-up, the median milliseconds of the forward and of forward+backward for
our C++ kernel, the pure-PyTorch reference and the best existing CPU
implementation (for warp: grid_sample; for structural_cost: monodepth2's SSIM,
reflection padding and five 3x3 average poolings; for the others the reference
*is* that implementation: one scatter_add over 4 corners, the loop over the 81
shifts, the monodepth2-style composition). It prints ratios, and the floor: the bytes
that must move at 15 GB/s or the FLOPs at 254 GFLOP/s (the float32 ceilings
measured on this machine kind), whichever is larger.
"""
import argparse
import statistics
import time

import torch
import torch.nn.functional as F

import epc_ops
from epc_ops import reference

COPY_BYTES_PER_S = 15e9
FP32_FLOPS_PER_S = 254e9

IMAGE_SHAPES = [(4, 3, 256, 832), (4, 3, 128, 416)]
PWC_SHAPES = [(4, 32, 64, 208), (4, 64, 32, 104), (4, 96, 16, 52), (4, 128, 8, 26), (4, 196, 4, 13)]


def median_ms(fn, repeats, min_seconds=0.2):
    fn()  # warm-up (allocator, thread pool, caches)
    times = []
    deadline = time.perf_counter() + min_seconds
    while len(times) < repeats or (time.perf_counter() < deadline and len(times) < 10 * repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def grid_sample_warp(x, flow, padding_mode="zeros"):
    """The usual PyTorch warp: flow -> normalised grid, grid_sample, validity mask."""
    B, _, H, W = x.shape
    ys, xs = torch.meshgrid(torch.arange(H, dtype=x.dtype), torch.arange(W, dtype=x.dtype), indexing="ij")
    px, py = xs + flow[:, 0], ys + flow[:, 1]
    grid = torch.stack([2 * px / max(W - 1, 1) - 1, 2 * py / max(H - 1, 1) - 1], -1)
    warped = F.grid_sample(x, grid, mode="bilinear", padding_mode=padding_mode, align_corners=True)
    valid = ((px >= 0) & (px <= W - 1) & (py >= 0) & (py <= H - 1)).unsqueeze(1).to(x.dtype)
    return warped, valid


def monodepth2_structural_cost(image, synthesized, beta=reference.SSIM_BETA):
    """The usual PyTorch structural cost: monodepth2's SSIM loss (ReflectionPad2d(1), five AvgPool2d(3, 1),
    clamp((1 - SSIM) / 2, 0, 1)) and L1, mean over channels."""
    x, y = F.pad(image, (1, 1, 1, 1), mode="reflect"), F.pad(synthesized, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x ** 2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y ** 2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    c1, c2 = reference.SSIM_C1, reference.SSIM_C2
    ssim_n = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    ssim_d = (mu_x ** 2 + mu_y ** 2 + c1) * (sigma_x + sigma_y + c2)
    cost = (1 - beta) * (image - synthesized).abs() + beta * torch.clamp((1 - ssim_n / ssim_d) / 2, 0, 1)
    return cost.mean(1, keepdim=True)


class Case:
    """One operator at one shape: inputs, the implementations, and the floor."""

    def __init__(self, op, shape, make_inputs, impls, floor_bytes, floor_flops=0.0):
        self.op, self.shape, self.make_inputs, self.impls = op, shape, make_inputs, impls
        self.floor_ms = 1e3 * max(floor_bytes / COPY_BYTES_PER_S, floor_flops / FP32_FLOPS_PER_S)


def _first(out):
    return out[0] if isinstance(out, tuple) else out


def time_case(case, repeats):
    inputs = case.make_inputs()
    grads_seed = None
    row = {}
    for name, fn in case.impls.items():
        with torch.no_grad():
            fwd = median_ms(lambda: fn(*inputs), repeats)
        leaves = [t.detach().requires_grad_(t.is_floating_point()) if isinstance(t, torch.Tensor) else t
                  for t in inputs]
        if grads_seed is None:
            out = fn(*leaves)
            outs = out if isinstance(out, tuple) else (out,)
            grads_seed = [torch.randn_like(o) for o in outs]

        def forward_backward():
            for t in leaves:
                if isinstance(t, torch.Tensor):
                    t.grad = None
            out = fn(*leaves)
            outs = out if isinstance(out, tuple) else (out,)
            differentiable = [(o, g) for o, g in zip(outs, grads_seed) if o.requires_grad]
            torch.autograd.backward([o for o, _ in differentiable], [g for _, g in differentiable])

        row[name] = (fwd, median_ms(forward_backward, repeats))
    return row


def cases(selected, small=False):
    def rand(*shape, scale=1.0):
        return torch.randn(*shape) * scale

    def sizes(shapes):
        # --small: a smoke run (the test suite uses it), 1/8 of each side.
        return [(B, C, max(H // 8, 2), max(W // 8, 2)) for B, C, H, W in shapes] if small else shapes

    out = []
    if "warp" in selected:
        for shape in sizes(IMAGE_SHAPES + PWC_SHAPES):
            B, C, H, W = shape
            N = B * H * W
            out.append(Case("warp", shape, lambda B=B, C=C, H=H, W=W: (rand(B, C, H, W), rand(B, 2, H, W, scale=3.0)),
                            {"ours": epc_ops.warp, "reference": reference.warp, "grid_sample": grid_sample_warp},
                            floor_bytes=4 * (5 * N * C + 7 * N)))
    if "splat" in selected:
        for shape in sizes([(4, 1, 256, 832), (4, 3, 128, 416)]):
            B, C, H, W = shape
            N = B * H * W
            out.append(Case("splat", shape, lambda B=B, C=C, H=H, W=W: (torch.rand(B, C, H, W), rand(B, 2, H, W, scale=3.0)),
                            {"ours": epc_ops.splat, "scatter_add": reference.splat},
                            floor_bytes=4 * (5 * N * C + 6 * N)))
    if "cost_volume" in selected:
        for shape in sizes(PWC_SHAPES):
            B, C, H, W = shape
            N = B * H * W
            out.append(Case("cost_volume", shape, lambda B=B, C=C, H=H, W=W: (rand(B, C, H, W), rand(B, C, H, W)),
                            {"ours": epc_ops.cost_volume, "81_shifts": reference.cost_volume},
                            floor_bytes=4 * (6 * N * C + 2 * 81 * N), floor_flops=6 * 81 * N * C))
    if "rigid_flow" in selected:
        for shape in sizes([(4, 1, 256, 832), (4, 1, 128, 416)]):
            B, _, H, W = shape
            N = B * H * W

            def make(B=B, H=H, W=W):
                K = torch.tensor([[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1.0]]).expand(B, 3, 3).contiguous()
                T = torch.eye(4).repeat(B, 1, 1)
                T[:, :3, 3] = rand(B, 3, scale=0.3)
                return torch.rand(B, 1, H, W) * 50 + 1, K, T

            out.append(Case("rigid_flow", shape, make, {"ours": epc_ops.rigid_flow, "monodepth2": reference.rigid_flow},
                            floor_bytes=4 * 9 * N))
    if "structural_cost" in selected:
        for shape in sizes(IMAGE_SHAPES + [(4, 3, 64, 192)]):
            B, C, H, W = shape
            N = B * H * W
            out.append(Case("structural_cost", shape, lambda B=B, C=C, H=H, W=W: (torch.rand(B, C, H, W), torch.rand(B, C, H, W)),
                            {"ours": epc_ops.structural_cost, "reference": reference.structural_cost,
                             "monodepth2": monodepth2_structural_cost},
                            floor_bytes=4 * (6 * N * C + 2 * N), floor_flops=200 * N * C))
    return out


def main(argv=None):
    ops = ["warp", "splat", "cost_volume", "rigid_flow", "structural_cost"]
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--op", nargs="*", default=ops, choices=ops, help="operators to time (default: all)")
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats per cell (median reported)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--small", action="store_true", help="1/8 of every image side: a quick smoke run")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32, median ms over >= {args.repeats} repeats")
    header = (f"{'op':<12} {'shape':<18} {'impl':<12} {'fwd':>8} {'fwd+bwd':>9} "
              f"{'speed-up fwd':>12} {'fwd+bwd':>8} {'floor':>7} {'x floor':>8}")
    print(header)
    print("-" * len(header))
    for case in cases(args.op, args.small):
        row = time_case(case, args.repeats)
        ours_f, ours_fb = row["ours"]
        for name, (fwd, fb) in row.items():
            is_ours = name == "ours"
            speed = "" if is_ours else f"{fwd / ours_f:>11.1f}x {fb / ours_fb:>7.1f}x"
            floor = f"{case.floor_ms:>7.2f} {ours_fb / case.floor_ms:>7.1f}x" if is_ours else ""
            print(f"{case.op:<12} {str(case.shape).replace(' ', ''):<18} {name:<12} {fwd:>8.2f} {fb:>9.2f} "
                  f"{speed:>21} {floor}")


if __name__ == "__main__":
    main()
