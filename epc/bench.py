"""Training-step benchmark: ``python -m epc.bench step``.

Times one full training step of each stage kind of Algorithm 1 (1: depth+motion,
2: flow, 3a: flow-guided depth, 3b: depth-guided flow) and splits it by part:

- each network's forward and backward (the backward is run separately from the
  loss backward: the networks' outputs are cut from the graph with
  ``detach().requires_grad_()``, the losses are back-propagated to them, then
  each network's outputs to its weights);
- the losses' forward, split by term and the HMP (``torch.profiler.record_function``
  scopes in epc.losses), and their backward;
- the five epc_ops operators (profiler self time of ``epc::*`` forward and
  backward kernels, wherever they run: in the losses and inside PWC-Net);
- the optimizer step; and the peak resident memory of the process.

Each size runs in its own subprocess so that the peak memory is its own (both
precisions together); within it the precisions' steps are interleaved on the same
networks, so that the bf16 / fp32 speed-up is measured side by side. The step time
reported is the median over repeats of the uncut step (what ``epc.train`` runs);
the parts are medians of the cut step.

    python -m epc.bench step                         # 128x416 and 256x832, batch 4, fp32 and bf16
    python -m epc.bench step --sizes 128x416 --precisions fp32 bf16 --repeats 5
    python -m epc.bench step --json results.json
"""
import argparse
import json
import subprocess
import sys
from collections.abc import Mapping, Sequence
from typing import Any

from . import profiling
from .models import INPUT_MULTIPLE


def print_result(r: Mapping[str, Any]) -> None:
    print(f"\n{r['size']}  {r['precision']}  batch {r['batch']}  width x{r['width']}  {r['threads']} threads  "
          f"peak RSS {r['peak_rss_mb']:.0f} MB (the size's process)")
    for key, s in r["stages"].items():
        print(f"  stage {key:<3} step {s['step'] * 1e3:9.1f} ms   operators {s['operators'] * 1e3:7.1f} ms "
              f"({100 * s['operators_share']:.1f}% of the step)")
        for part, seconds in s["parts"].items():
            print(f"      {part:<32}{seconds * 1e3:9.1f} ms")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m epc.bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=["step"], help="what to benchmark (step: one training step per stage)")
    parser.add_argument("--sizes", nargs="+", default=["128x416", "256x832"], help="HxW, multiples of 8")
    parser.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    parser.add_argument("--stages", nargs="+", default=list(profiling.STAGES), choices=list(profiling.STAGES))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--width", type=float, default=1.0, help="channel multiplier of all three networks")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", help="also write the results to this file")
    parser.add_argument("--in-process", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    sizes = []
    for s in args.sizes:
        try:
            h, w = (int(v) for v in s.lower().split("x"))
        except ValueError:
            parser.error(f"--sizes: expected HxW such as 128x416, got {s!r}")
        if h % INPUT_MULTIPLE or w % INPUT_MULTIPLE:
            parser.error(f"--sizes: {s}: height and width must be multiples of {INPUT_MULTIPLE} (the networks' inputs)")
        sizes.append((h, w))
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    results = []
    for h, w in sizes:
        if args.in_process:
            rs = profiling.bench_one(h, w, args.precisions, args.stages, args.repeats, args.width, args.threads)
        else:   # a subprocess per size: its peak memory is that size's own
            cmd = [sys.executable, "-m", "epc.bench", "step", "--in-process", "--sizes", f"{h}x{w}",
                   "--precisions", *args.precisions, "--stages", *args.stages, "--repeats", str(args.repeats),
                   "--width", str(args.width), "--json", "/dev/stdout"]
            if args.threads:
                cmd += ["--threads", str(args.threads)]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            rs = json.loads(out.strip().splitlines()[-1])
        results += rs
        if not (args.in_process and args.json == "/dev/stdout"):
            for r in rs:
                print_result(r)
    if len(args.precisions) > 1 and "fp32" in args.precisions and not args.in_process:
        print("\nspeed-up of bf16 over fp32 (step time)")
        for h, w in sizes:
            fp32 = next(r for r in results if r["size"] == f"{h}x{w}" and r["precision"] == "fp32")
            bf16 = next(r for r in results if r["size"] == f"{h}x{w}" and r["precision"] == "bf16")
            print(f"  {h}x{w}: " + "  ".join(f"stage {k} {fp32['stages'][k]['step'] / bf16['stages'][k]['step']:.2f}x"
                                               for k in args.stages))
    if args.json:
        with open(args.json, "w") as f:
            f.write(json.dumps(results) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
