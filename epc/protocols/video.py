"""The held-out protocol of one's own footage, which has no ground truth: how well each held-out
target frame is synthesised from its two neighbours.

- rigid: the target's depth, MotionNet's poses T_{t->s} and K give the rigid flow t -> s; the
  source warped by it (border padding) is compared with the target;
- flow: the same with OptFlowNet's F_{t->s};
- identity (the baseline): the source itself, unwarped (a static camera and scene).

Each number is the structural matching cost of the losses (0.15 L1 + 0.85 (1 - SSIM) / 2, in
[0, 1]) averaged over pixels, both sources and every held-out snippet; lower is better.
"""
from collections.abc import Sequence
from typing import Any

import torch
from torch.utils.data import Dataset

import epc_ops

from ..data.base import stack_samples
from ..losses import structural_cost
from ..runs import Networks

PROTOCOL = {"photometric": "structural cost (0.15 L1 + 0.85 (1 - SSIM) / 2) of the target against each source "
                           "warped to it (border padding), mean over pixels, both sources and the held-out snippets",
            "rigid": "warped by the rigid flow of DepthNet, MotionNet and K",
            "flow": "warped by OptFlowNet's flow",
            "identity": "the source unwarped (baseline)"}


def _batches(dataset: Dataset, batch_size: int, max_batches: int | None):
    starts = list(range(0, len(dataset), batch_size))[:max_batches]
    for start in starts:
        items = [dataset[k] for k in range(start, min(len(dataset), start + batch_size))]
        yield stack_samples(items, ("target", "sources", "K"))


def _mean_cost(target: torch.Tensor, synthesized: Sequence[torch.Tensor]) -> torch.Tensor:
    """Per-snippet cost (B,), the mean over pixels and over the sources."""
    return torch.stack([structural_cost(target, s).mean((1, 2, 3)) for s in synthesized]).mean(0)


def evaluate_photometric(nets: Networks, dataset: Dataset, batch_size: int = 4, max_batches: int | None = None
                         ) -> dict[str, dict[str, float]]:
    """{"photometric": {"rigid", "flow"}} of the networks on held-out snippets (eval.json's layout)."""
    sums, count = {"rigid": 0.0, "flow": 0.0}, 0
    with torch.no_grad():
        for batch in _batches(dataset, batch_size, max_batches):
            target, sources, K = batch["target"], batch["sources"], batch["K"]
            depth = nets.depth(target)
            poses = nets.poses(target, sources[:, 0], sources[:, 1]).float()
            rigid, flow = [], []
            for k in range(2):
                source = sources[:, k]
                rigid_flow, _ = epc_ops.rigid_flow(depth, K, poses[:, k])
                rigid.append(epc_ops.warp(source, rigid_flow, "border")[0])
                flow.append(epc_ops.warp(source, nets.flows(target, source)[0], "border")[0])
            sums["rigid"] += float(_mean_cost(target, rigid).sum())
            sums["flow"] += float(_mean_cost(target, flow).sum())
            count += target.shape[0]
    return {"photometric": {k: v / count for k, v in sums.items()}}


def baselines(dataset: Dataset, batch_size: int = 4, max_batches: int | None = None) -> dict[str, dict[str, float]]:
    """{"photometric": {"identity"}}: the cost of the unwarped sources."""
    total, count = 0.0, 0
    for batch in _batches(dataset, batch_size, max_batches):
        total += float(_mean_cost(batch["target"], list(batch["sources"].unbind(1))).sum())
        count += batch["target"].shape[0]
    return {"photometric": {"identity": total / count}}


def print_results(result: dict[str, Any]) -> None:
    """The held-out table of a run on one's own footage (eval.json's layout, as epc.training writes it)."""
    stages = list(result["stages"])
    print("\nHeld-out view synthesis (structural cost, lower is better; identity = unwarped sources: "
          f"{result['baselines']['photometric']['identity']:.4f})")
    print(f"{'stage':<22}{'rigid':>10}{'flow':>10}")
    for name in stages:
        p = result["stages"][name]["photometric"]
        print(f"{name:<22}{p['rigid']:>10.4f}{p['flow']:>10.4f}")
