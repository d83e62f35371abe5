"""The training-step benchmark's measurements (``python -m epc.bench step`` is the command line; its
help describes the protocol): one full training step of each stage kind, and the same step with
the graph cut between the networks and the losses so that each part is timed alone."""
import dataclasses
import resource
import statistics
import time
from collections.abc import Sequence
from typing import Any

import torch

from . import config as cfg
from . import training as tr
from .data.synthetic import intrinsics
from .losses import needed_networks
from .runs import build_networks


STAGES = {"1": "1_depth_motion", "2": "2_flow", "3a": "3a_depth_round1", "3b": "3b_flow_round1"}


OPERATORS = ("warp", "splat", "cost_volume", "rigid_flow", "structural_cost")


def make_config(height: int, width: int, precision: str, width_multiplier: float) -> cfg.TrainConfig:
    config = cfg.preset("kitti-mono")
    config.data.height, config.data.width, config.precision = height, width, precision
    m = config.model
    m.depth_width = m.motion_width = m.flow_width = width_multiplier
    return config


def make_batch(config: cfg.TrainConfig, seed: int = 0) -> dict[str, torch.Tensor]:
    """A batch of the synthetic world's layout with random images (timing does not depend on content)."""
    g = torch.Generator().manual_seed(seed)
    B, H, W = config.data.batch_size, config.data.height, config.data.width
    K = torch.as_tensor(intrinsics(H, W), dtype=torch.float32)
    return {"target": torch.rand(B, 3, H, W, generator=g), "sources": torch.rand(B, 2, 3, H, W, generator=g),
            "K": K.expand(B, 3, 3).contiguous()}


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def _cut(tensors):
    """Leaf copies of network outputs (nested lists), so the loss backward stops at them."""
    if tensors is None:
        return None
    if isinstance(tensors, list):
        return [_cut(t) for t in tensors]
    return tensors.detach().requires_grad_(tensors.requires_grad)


def _pairs(outputs, leaves):
    if outputs is None:
        return []
    if isinstance(outputs, list):
        return [p for o, l in zip(outputs, leaves) for p in _pairs(o, l)]
    return [(outputs, leaves.grad)] if leaves.grad is not None else []


def _network_backward(outputs, leaves):
    pairs = _pairs(outputs, leaves)
    if pairs:
        torch.autograd.backward([o for o, _ in pairs], [g for _, g in pairs])


def cut_step(nets: tr.Nets, batch: tr.Batch, stage: cfg.StageConfig, config: cfg.TrainConfig,
             optimizer: torch.optim.Optimizer) -> dict[str, float]:
    """One step with the graph cut between networks and losses; returns {part: seconds}."""
    weights = tr.stage_weights(stage, config)
    need_depth, need_flow = needed_networks(weights)
    t = {}
    optimizer.zero_grad(set_to_none=True)
    disp_t = disp_s = poses = flows_ts = flows_st = None
    if need_depth:
        (disp_t, disp_s), t["depth_net.forward"] = _timed(lambda: tr.depth_outputs(nets, batch, stage, config, weights))
        poses, t["motion_net.forward"] = _timed(lambda: tr.motion_outputs(nets, batch, stage, config))
    if need_flow:
        (flows_ts, flows_st), t["flow_net.forward"] = _timed(lambda: tr.flow_outputs(nets, batch, stage, config))
    leaves = [_cut(x) for x in (disp_t, disp_s, poses, flows_ts, flows_st)]
    (total, _), t["losses.forward"] = _timed(lambda: tr.stage_losses(batch, stage, config, weights, *leaves))
    _, t["losses.backward"] = _timed(total.backward)
    if stage.train == "depth_motion":
        _, t["depth_net.backward"] = _timed(lambda: _network_backward([disp_t, disp_s], [leaves[0], leaves[1]]))
        _, t["motion_net.backward"] = _timed(lambda: _network_backward(poses, leaves[2]))
    else:
        _, t["flow_net.backward"] = _timed(lambda: _network_backward([flows_ts, flows_st], [leaves[3], leaves[4]]))
    _, t["optimizer"] = _timed(optimizer.step)
    return t


def full_step(nets: tr.Nets, batch: tr.Batch, stage: cfg.StageConfig, config: cfg.TrainConfig,
              optimizer: torch.optim.Optimizer) -> None:
    """The step epc.train runs (train_step: losses, backward, gradient check, Adam)."""
    tr.train_step(nets, nets, tr.trained_networks(stage), optimizer, batch, stage, config, step=0)


def _operator_of(event_name):
    """The epc_ops operator a profiler event belongs to, or None. The forward kernel shows up as
    'GeneratedBackwardFor_epc_<op>_default' (the autograd wrapper's redispatch), the backward as
    'epc::<op>_backward' plus its autograd node."""
    for op in OPERATORS:
        if event_name.startswith((f"epc::{op}", f"GeneratedBackwardFor_epc_{op}_")):
            return op
    return None


def profile_scopes(nets: tr.Nets, batch: tr.Batch, stage: cfg.StageConfig, config: cfg.TrainConfig,
                   optimizer: torch.optim.Optimizer) -> tuple[dict[str, float], float]:
    """(seconds per profiler scope of one full step: epc::* operators and the loss scopes, the
    wall-clock seconds of that profiled step)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        full_step(nets, batch, stage, config, optimizer)
        wall = time.perf_counter() - start
    out = {}
    for event in prof.key_averages():
        name = event.key
        op = _operator_of(name)
        if op is not None:
            key = f"op.{op}.{'backward' if 'ackward' in name.replace('GeneratedBackwardFor', '') else 'forward'}"
            out[key] = out.get(key, 0.0) + event.self_cpu_time_total / 1e6
        elif name.startswith("loss.") or name == "hmp":
            out[f"losses.{name}"] = event.cpu_time_total / 1e6   # forward only: the scopes do not cover autograd
    return out, wall


def bench_one(height: int, width: int, precisions: Sequence[str], stages: Sequence[str], repeats: int,
              width_multiplier: float, threads: int | None) -> list[dict[str, Any]]:
    """All stages at one size, in this process, for each precision. The precisions' steps are
    interleaved (fp32, bf16, fp32, bf16, ...) on the same networks, so that a drift in the
    machine's speed meets both alike and
    the speed-up is a side-by-side measurement. Returns a JSON-able dict per precision."""
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    configs = {p: make_config(height, width, p, width_multiplier) for p in precisions}
    nets = build_networks(configs[precisions[0]])
    batch = make_batch(configs[precisions[0]])
    by_name = {s.name: s for s in configs[precisions[0]].stages}
    results = {p: {"size": f"{height}x{width}", "precision": p, "batch": configs[p].data.batch_size,
                   "threads": torch.get_num_threads(), "width": width_multiplier, "stages": {}} for p in precisions}
    for key in stages:
        stage = by_name[STAGES[key]]
        trainable = tr.stage_networks(nets, stage)
        # A vanishing learning rate: every step does the optimizer's work without moving the weights far.
        optimizer = tr.make_optimizer(nets, trainable, dataclasses.replace(stage, lr=1e-12))
        steps, parts, scopes, profiled = ({p: [] for p in precisions} for _ in range(4))
        for p in precisions:
            full_step(nets, batch, stage, configs[p], optimizer)       # warm-up (oneDNN primitives, pages)
        for _ in range(repeats):
            for p in precisions:
                steps[p].append(_timed(lambda: full_step(nets, batch, stage, configs[p], optimizer))[1])
        for _ in range(repeats):
            for p in precisions:
                parts[p].append(cut_step(nets, batch, stage, configs[p], optimizer))
        for _ in range(max(1, repeats // 2)):
            for p in precisions:
                scope_times, wall = profile_scopes(nets, batch, stage, configs[p], optimizer)
                scopes[p].append(scope_times)
                profiled[p].append(wall)
        for p in precisions:
            median = {k: statistics.median(q.get(k, 0.0) for q in parts[p]) for k in parts[p][0]}
            median.update({k: statistics.median(q.get(k, 0.0) for q in scopes[p])
                           for k in sorted(set().union(*scopes[p]))})
            ops = sum(v for k, v in median.items() if k.startswith("op."))
            step = statistics.median(steps[p])
            # The share is of the profiled steps themselves: against the separately timed steps it
            # could pass 1 when the machine's speed changed in between.
            results[p]["stages"][key] = {"step": step, "steps": steps[p], "parts": median, "operators": ops,
                                         "operators_share": ops / statistics.median(profiled[p])}
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    for r in results.values():
        r["peak_rss_mb"] = peak    # of the process: all precisions at this size
    return [results[p] for p in precisions]
