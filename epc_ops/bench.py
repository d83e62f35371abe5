"""Operator benchmark: ``python -m epc_ops.bench [--op NAME ...] [--repeats N] [--portable DIR]``.

For each operator and shape of docs/operators.md ("Benchmark") it times, in this one process and after warm-up, our
C++ kernel, the pure-PyTorch reference and the best existing CPU implementation (for warp:
grid_sample; for structural_cost: monodepth2's SSIM loss, reflection padding and five 3x3
average poolings; for the others the reference *is* that implementation: one scatter_add over
4 corners, the loop over the 81 shifts, the monodepth2-style composition). The implementations
take turns, one timed sample each per round, so a change in the machine's load hits them all
alike; the medians of the forward (no autograd) and of forward+backward are reported, and
backward = forward+backward - forward.

The floor of a case is the bytes its forward+backward must read and write at the copy
bandwidth, or its FLOPs at the float32 matrix-multiply rate, whichever is larger; both
ceilings are measured at start-up in this process with its threads. "GB/s" / "GF/s" is what
our forward+backward achieves against that floor's bytes or FLOPs.

--portable DIR adds a column: our forward+backward from a second build of the library, made
without -march=native (the one a binary wheel ships):
    EPC_PORTABLE=1 python setup.py build_ext --build-lib build/portable --build-temp build/portable-temp
    python -m epc_ops.bench --portable build/portable
It runs in a child process (one process can hold only one epc library), taking its turn in
every round.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import torch
import torch.nn.functional as F

import epc_ops
from epc_ops import reference

IMAGE_SHAPES = [(4, 3, 256, 832), (4, 3, 128, 416)]
PWC_SHAPES = [(4, 32, 64, 208), (4, 64, 32, 104), (4, 96, 16, 52), (4, 128, 8, 26), (4, 196, 4, 13)]
MIN_SAMPLE_S = 2e-3   # a timed sample repeats a call until it lasts this long (tiny shapes)


def measure_ceilings(seconds=0.3):
    """(copy bytes/s, float32 FLOP/s) of this process: the best of repeated 64 MiB copies
    (read + write counted) and 1024^3 matrix products."""
    src = torch.rand(16 << 20)
    dst = torch.empty_like(src)
    a, b = torch.rand(1024, 1024), torch.rand(1024, 1024)

    def best(fn):
        fn()
        times, deadline = [], time.perf_counter() + seconds
        while time.perf_counter() < deadline or len(times) < 3:
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return min(times)

    copy_s = best(lambda: dst.copy_(src))
    mm_s = best(lambda: torch.mm(a, b))
    return 2 * src.numel() * 4 / copy_s, 2 * 1024 ** 3 / mm_s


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
    """One operator at one shape: inputs, the implementations, and the floor's bytes and FLOPs."""

    def __init__(self, op, shape, make_inputs, impls, floor_bytes, floor_flops=0.0):
        self.op, self.shape, self.make_inputs, self.impls = op, shape, make_inputs, impls
        self.floor_bytes, self.floor_flops = floor_bytes, floor_flops

    def floor_ms(self, copy_bytes_per_s, flops_per_s):
        return 1e3 * max(self.floor_bytes / copy_bytes_per_s, self.floor_flops / flops_per_s)


class Timer:
    """One implementation of one case: fwd() and fwd_bwd() each time one sample (ms per call)."""

    def __init__(self, fn, inputs):
        self.fn, self.inputs = fn, inputs
        self.leaves = [t.detach().requires_grad_(t.is_floating_point()) if isinstance(t, torch.Tensor) else t
                       for t in inputs]
        outs = self._outputs(self.leaves)
        gen = torch.Generator().manual_seed(1)
        self.seeds = [torch.randn(o.shape, generator=gen, dtype=o.dtype) for o in outs]
        self.calls = {}
        for kind in ("fwd", "fwd_bwd"):   # warm-up, and the calls per sample
            self.calls[kind] = 1
            once = self._sample(kind)
            self.calls[kind] = max(1, int(MIN_SAMPLE_S / max(once, 1e-9)))

    def _outputs(self, args):
        out = self.fn(*args)
        return out if isinstance(out, tuple) else (out,)

    def _run(self, kind):
        if kind == "fwd":
            with torch.no_grad():
                self.fn(*self.inputs)
            return
        for t in self.leaves:
            if isinstance(t, torch.Tensor):
                t.grad = None
        pairs = [(o, g) for o, g in zip(self._outputs(self.leaves), self.seeds) if o.requires_grad]
        torch.autograd.backward([o for o, _ in pairs], [g for _, g in pairs])

    def _sample(self, kind):
        start = time.perf_counter()
        for _ in range(self.calls[kind]):
            self._run(kind)
        return (time.perf_counter() - start) / self.calls[kind]

    def sample(self):
        return 1e3 * self._sample("fwd"), 1e3 * self._sample("fwd_bwd")


def _inputs(case, index):
    torch.manual_seed(1000 + index)   # the same inputs in the portable child
    return case.make_inputs()


class PortableChild:
    """Our kernels from another build of epc_ops._C, in a child process that times one case
    sample at a time on request (see the module docstring)."""

    def __init__(self, build_dir, ops, small, threads):
        libs = [f for f in os.listdir(os.path.join(build_dir, "epc_ops")) if f.startswith("_C") and f.endswith(".so")]
        if not libs:
            raise SystemExit(f"epc_ops.bench: no epc_ops/_C*.so under {build_dir}")
        self.tmp = tempfile.TemporaryDirectory()
        package = os.path.join(self.tmp.name, "epc_ops")
        os.mkdir(package)
        here = os.path.dirname(os.path.abspath(__file__))
        for f in os.listdir(here):
            if f.endswith(".py"):
                os.symlink(os.path.join(here, f), os.path.join(package, f))
        os.symlink(os.path.abspath(os.path.join(build_dir, "epc_ops", libs[0])), os.path.join(package, libs[0]))
        env = dict(os.environ, PYTHONPATH=self.tmp.name)
        argv = [sys.executable, "-P", "-m", "epc_ops.bench", "--serve", "--threads", str(threads), "--op", *ops]
        if small:
            argv.append("--small")
        self.proc = subprocess.Popen(argv, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        hello = json.loads(self.proc.stdout.readline())
        self.library = os.path.realpath(hello["library"])

    def ask(self, request):
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self):
        self.proc.stdin.close()
        self.proc.wait()
        self.tmp.cleanup()


def serve(ops, small):
    """The portable child: {"case": i, "prepare": true} builds the timer, {"case": i} times one sample."""
    print(json.dumps({"library": epc_ops._C.__file__ if hasattr(epc_ops, "_C") else ""}), flush=True)
    all_cases = cases(ops, small)
    timers = {}
    for line in sys.stdin:
        request = json.loads(line)
        i = request["case"]
        if request.get("prepare"):
            timers = {i: Timer(all_cases[i].impls["ours"], _inputs(all_cases[i], i))}
            print(json.dumps({"ok": True}), flush=True)
        else:
            print(json.dumps(timers[i].sample()), flush=True)


def time_case(case, index, repeats, child=None):
    """{impl: (median fwd ms, median fwd+bwd ms)}, the implementations (and the child) taking turns."""
    inputs = _inputs(case, index)
    timers = {name: Timer(fn, inputs) for name, fn in case.impls.items()}
    samples = {name: [] for name in timers}
    if child is not None:
        child.ask({"case": index, "prepare": True})
        samples["portable"] = []
    for _ in range(repeats):
        for name, timer in timers.items():
            samples[name].append(timer.sample())
        if child is not None:
            samples["portable"].append(child.ask({"case": index}))
    return {name: (statistics.median(f for f, _ in s), statistics.median(fb for _, fb in s))
            for name, s in samples.items()}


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
    parser = argparse.ArgumentParser(prog="python -m epc_ops.bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--op", nargs="*", default=ops, choices=ops, help="operators to time (default: all)")
    parser.add_argument("--repeats", type=int, default=9, help="rounds of timed samples per case (medians reported)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--small", action="store_true", help="1/8 of every image side: a quick smoke run")
    parser.add_argument("--portable", metavar="DIR", default=None,
                        help="a build folder (--build-lib) of an EPC_PORTABLE=1 build: adds its column")
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.serve:
        return serve(args.op, args.small)
    copy_bw, mm_flops = measure_ceilings()
    child = PortableChild(args.portable, args.op, args.small, torch.get_num_threads()) if args.portable else None
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32, median ms of {args.repeats} "
          f"interleaved rounds; ceilings measured here: copy {copy_bw / 1e9:.1f} GB/s, "
          f"matmul {mm_flops / 1e9:.0f} GFLOP/s")
    if child is not None:
        print(f"portable: {child.library}")
    header = (f"{'op':<15} {'shape':<15} {'impl':<11} {'fwd':>7} {'bwd':>7} {'fwd+bwd':>8} "
              f"{'x fwd':>6} {'x f+b':>6} {'floor':>6} {'x floor':>7} {'achieved':>14}"
              + (f" {'portable':>8} {'x floor':>7}" if child else ""))
    print(header)
    print("-" * len(header))
    try:
        for index, case in enumerate(cases(args.op, args.small)):
            row = time_case(case, index, args.repeats, child)
            floor = case.floor_ms(copy_bw, mm_flops)
            ours_f, ours_fb = row["ours"]
            for name, (fwd, fb) in row.items():
                if name == "portable":
                    continue
                line = (f"{case.op:<15} {str(case.shape).replace(' ', ''):<15} {name:<11} {fwd:>7.2f} "
                        f"{fb - fwd:>7.2f} {fb:>8.2f}")
                if name == "ours":
                    compute_bound = case.floor_flops / mm_flops > case.floor_bytes / copy_bw
                    achieved = (f"{case.floor_flops / fb / 1e6:>6.1f}/{mm_flops / 1e9:.0f} GF/s" if compute_bound
                                else f"{case.floor_bytes / fb / 1e6:>6.1f}/{copy_bw / 1e9:.0f} GB/s")
                    line += f" {'':>6} {'':>6} {floor:>6.2f} {fb / floor:>6.1f}x {achieved:>14}"
                    if child is not None:
                        pf = row["portable"][1]
                        line += f" {pf:>8.2f} {pf / floor:>6.1f}x"
                else:
                    line += f" {fwd / ours_f:>5.1f}x {fb / ours_fb:>5.1f}x"
                print(line, flush=True)
    finally:
        if child is not None:
            child.close()


if __name__ == "__main__":
    main()
