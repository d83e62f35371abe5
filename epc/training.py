"""The training of EPC++: one optimisation step of a stage of Algorithm 1 and the loop over the
stages (checkpoints, exact resume, TensorBoard, held-out evaluation at every stage end, DDP).

``train(config, out_dir)`` runs every stage of a configuration (epc.config) and returns the
evaluation dict; ``python -m epc.train`` is its command line. The run directory receives
config.json, checkpoint.pt (atomic, epc.runs), TensorBoard events (every loss term, the learning
rate, pictures of the input, depth, flow, V and S) and, on the synthetic world, eval.json and the
learning curves: held-out metrics before the first step, at every stage end and every curve_every
steps (eval.json "curve", TensorBoard heldout/<task>/<metric>, curves.png).
"""
import json
import os
import sys
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import Dataset

from . import config as cfg
from .geometry import pose_vec_to_mat
from .losses import LossTerms, LossWeights, needed_networks, needs_source_depth, snippet_losses
from .progress import ProgressBar
from .protocols.synthetic import baselines, evaluate_networks, print_results, protocol as synthetic_protocol
from .protocols import video as video_protocol
from .runs import (CHECKPOINT, Networks, build_datasets, build_networks, build_validation_set, load_checkpoint,
                   save_checkpoint)

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter

Nets = Mapping[str, nn.Module]          # {"depth": DepthNet, "motion": MotionNet, "flow": OptFlowNet}
Batch = Mapping[str, torch.Tensor]      # a collated batch of samples (see epc.data.base)
PerSource = list[list[torch.Tensor]]    # per source frame, one map per scale (disparities, flows)


class NonFiniteLoss(RuntimeError):
    pass


def batch_indices(step: int, batch_size: int, size: int, seed: int, stage_index: int, rank: int = 0,
                  world: int = 1) -> list[int]:
    """The dataset indices of a step: a deterministic function of (seed, stage, step), so a
    resumed run sees exactly the batches the killed one would have seen."""
    out = []
    for k in range(batch_size):
        n = (step * world + rank) * batch_size + k
        epoch, pos = divmod(n, size)
        g = torch.Generator().manual_seed(seed * 1_000_003 + stage_index * 10_007 + epoch)
        out.append(int(torch.randperm(size, generator=g)[pos]))
    return out


def collate(dataset: Dataset, indices: Sequence[int]) -> dict[str, torch.Tensor]:
    items = [dataset[i] for i in indices]
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def stage_weights(stage: cfg.StageConfig, config: cfg.TrainConfig) -> LossWeights:
    """The stage's LossWeights: its lambda vector, plus the stereo weights in depth stages."""
    weights = LossWeights.from_vector(stage.lambdas, cvs=config.stereo_weights[0], cs=config.stereo_weights[1],
                                      lr=config.stereo_weights[2])
    if stage.train != "depth_motion":   # the stereo terms train depth only
        weights.cvs = weights.cs = weights.lr = 0.0
    return weights


def _layout(x, config):
    return x.contiguous(memory_format=torch.channels_last) if config.channels_last else x


def _autocast(config):
    # bf16: the networks run under CPU autocast; geometry and losses stay in float32.
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=config.precision == "bf16")


def depth_outputs(nets: Nets, batch: Batch, stage: cfg.StageConfig, config: cfg.TrainConfig, weights: LossWeights
                  ) -> tuple[list[torch.Tensor], PerSource | None]:
    """Disparities of (target, [source 0, source 1]): each frame's depth once per step, one
    DepthNet call on the 3B frames; where no weighted term uses the sources' depth, on the B
    targets only, and (target, None). (With batch norm on, its statistics then come from the
    targets alone.)"""
    target = batch["target"]
    B = target.shape[0]
    sources = needs_source_depth(weights, needed_networks(weights)[1])
    frames = torch.cat([target, batch["sources"][:, 0], batch["sources"][:, 1]]) if sources else target
    with torch.set_grad_enabled(stage.train == "depth_motion"), _autocast(config):
        disps = [d.float() for d in nets["depth"](_layout(frames, config))]
    if not sources:
        return disps, None
    return [d[:B] for d in disps], [[d[B:2 * B] for d in disps], [d[2 * B:] for d in disps]]


def motion_outputs(nets: Nets, batch: Batch, stage: cfg.StageConfig, config: cfg.TrainConfig) -> list[torch.Tensor]:
    """T_{t->s} (B, 4, 4) for both sources, from one MotionNet call."""
    target, sources = batch["target"], batch["sources"]
    with torch.set_grad_enabled(stage.train == "depth_motion"), _autocast(config):
        vec = nets["motion"](_layout(torch.cat([target, sources[:, 0], sources[:, 1]], 1), config))
    return [pose_vec_to_mat(vec[:, k].float()) for k in range(2)]


def flow_outputs(nets: Nets, batch: Batch, stage: cfg.StageConfig, config: cfg.TrainConfig
                 ) -> tuple[PerSource, PerSource]:
    """(F_{t->s}, F_{s->t}) per source, 4 scales each: both directions for both sources in one
    call, sharing the feature pyramids."""
    target, sources = batch["target"], batch["sources"]
    B = target.shape[0]
    with torch.set_grad_enabled(stage.train == "flow"), _autocast(config):
        forward, backward = nets["flow"](_layout(target, config), [_layout(sources[:, k], config) for k in range(2)],
                                         both_directions=True)
    forward, backward = [f.float() for f in forward], [f.float() for f in backward]
    return [[f[:B] for f in forward], [f[B:] for f in forward]], [[f[:B] for f in backward], [f[B:] for f in backward]]


def stage_losses(batch: Batch, stage: cfg.StageConfig, config: cfg.TrainConfig, weights: LossWeights,
                 disp_t: list[torch.Tensor] | None, disp_s: PerSource | None, poses: list[torch.Tensor] | None,
                 flows_ts: PerSource | None, flows_st: PerSource | None) -> tuple[torch.Tensor, LossTerms]:
    """The loss terms of a batch given the networks' outputs (None where a stage needs none)."""
    # Every sample's own signed baseline: a batch mixes left-camera (+b) and right-camera (-b) targets.
    stereo = (batch["target_right"], batch["baseline"]) if config.data.stereo and stage.train == "depth_motion" else None
    sources = batch["sources"]
    return snippet_losses(batch["target"], [sources[:, 0], sources[:, 1]], disp_t, disp_s, flows_ts, flows_st, poses,
                          batch["K"], weights, stage.alpha_s, stereo=stereo, reprojection=config.reprojection,
                          fc_region=config.fc_region, flow_scales=config.flow_scales)


def forward_losses(nets: Nets, batch: Batch, stage: cfg.StageConfig, config: cfg.TrainConfig
                   ) -> tuple[torch.Tensor, LossTerms]:
    """Runs the networks a stage needs (the frozen ones without gradient) and the losses."""
    weights = stage_weights(stage, config)
    need_depth, need_flow = needed_networks(weights)
    disp_t = disp_s = poses = flows_ts = flows_st = None
    if need_depth:
        disp_t, disp_s = depth_outputs(nets, batch, stage, config, weights)
        poses = motion_outputs(nets, batch, stage, config)
    if need_flow:
        flows_ts, flows_st = flow_outputs(nets, batch, stage, config)
    return stage_losses(batch, stage, config, weights, disp_t, disp_s, poses, flows_ts, flows_st)


MAX_SKIPPED_STEPS = 20   # bf16 updates skipped for non-finite gradients before a stage gives up


def non_finite_gradients(nets: Nets, trainable: Sequence[str]) -> list[str]:
    """Names of the trainable parameters whose gradient holds NaN or inf. First one fused pass
    over all gradients (GradScaler's check, which multiplies them by 1: values unchanged): 3.8 ms
    against 28 ms for one isfinite per parameter on a 2-core Intel Xeon, 10% of a default-run stage-1 step.
    The names are looked up only when it finds something."""
    named = [(f"{n}.{name}", p.grad) for n in trainable for name, p in nets[n].named_parameters()
             if p.grad is not None]
    fused_check = getattr(torch, "_amp_foreach_non_finite_check_and_unscale_", None)   # private: torch is pinned
    found = fused_check is None   # without it, every parameter is looked at
    if fused_check is not None:
        groups = {}
        for _, g in named:
            groups.setdefault((g.device, g.dtype), []).append(g)
        for (device, _), grads in groups.items():
            flag = torch.zeros((), device=device)
            fused_check(grads, flag, torch.ones((), device=device))
            found |= bool(flag)
    return [name for name, g in named if not torch.isfinite(g).all()] if found else []


def trained_networks(stage: cfg.StageConfig) -> list[str]:
    """Names of the networks a stage trains."""
    return ["depth", "motion"] if stage.train == "depth_motion" else ["flow"]


def stage_networks(nets: Nets, stage: cfg.StageConfig) -> list[str]:
    """Puts the networks a stage trains in train mode with gradients and freezes the others;
    returns the names of the trained ones."""
    trainable = trained_networks(stage)
    for name, net in nets.items():
        net.train(name in trainable)
        for p in net.parameters():
            p.requires_grad_(name in trainable)
    return trainable


def make_optimizer(nets: Nets, trainable: Sequence[str], stage: cfg.StageConfig) -> torch.optim.Adam:
    # fused: one kernel over all parameters, 3.5x faster than the per-tensor loop on a 2-core Intel Xeon
    # (29 against 103 ms a step for DepthNet + MotionNet at width 1).
    return torch.optim.Adam([p for n in trainable for p in nets[n].parameters()], lr=stage.lr, betas=(0.9, 0.999),
                            fused=True)


def train_step(nets: Nets, wrapped: Nets, trainable: Sequence[str], optimizer: torch.optim.Optimizer, batch: Batch,
               stage: cfg.StageConfig, config: cfg.TrainConfig, step: int) -> tuple[torch.Tensor, LossTerms, list[str]]:
    """One optimisation step of `stage` on `batch` (wrapped: the networks as the forward pass
    sees them, DDP-wrapped where distributed). Returns (total, terms, bad): bad names the
    parameters whose gradient is non-finite, in which case (bf16 only) no update was made."""
    total, terms = forward_losses(wrapped, batch, stage, config)
    check_finite(total, terms, stage, step)
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    bad = non_finite_gradients(nets, trainable)
    if bad and config.precision != "bf16":
        raise NonFiniteLoss(f"non-finite gradient at stage {stage.name!r}, step {step} in {bad[:3]}; "
                            "the last good checkpoint is kept")
    if not bad:
        optimizer.step()
    return total, terms, bad


def check_finite(total: torch.Tensor, terms: LossTerms, stage: cfg.StageConfig, step: int) -> None:
    if torch.isfinite(total):
        return
    bad = [name for name, value in terms.as_dict().items() if not torch.isfinite(value)]
    raise NonFiniteLoss(f"non-finite loss at stage {stage.name!r}, step {step}: term(s) {bad or ['total']} "
                        f"= {[float(terms.as_dict()[n]) for n in bad]}; the last good checkpoint is kept")


def make_writer(out_dir: str, enabled: bool) -> "SummaryWriter | None":
    if not enabled:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:   # tensorboard not installed: scalars still go to the progress line
        print("epc.train: tensorboard is not installed; no TensorBoard events are written", file=sys.stderr)
        return None
    return SummaryWriter(os.path.join(out_dir, "tensorboard"))


def log_pictures(writer: "SummaryWriter", nets: Nets, batch: Batch, global_step: int, prefix: str = "") -> None:
    """Input, depth, flow (colour-coded), V and S of the first item of a batch (tags after ``prefix``)."""
    from .visualize import colorize_depth, flow_to_color
    from .hmp import parse_motion

    with torch.no_grad():
        target, source = batch["target"][:1], batch["sources"][:1, 1]
        disp = nets["depth"](target)[0][:, :1]
        forward, backward = nets["flow"].forward_both(target, source)
        vec = nets["motion"](torch.cat([target, batch["sources"][:1, 0], source], 1))
        parsed = parse_motion(1 / disp, 1 / nets["depth"](source)[0][:, :1], forward[0], backward[0], batch["K"][:1],
                              pose_vec_to_mat(vec[:, 1]), 0.01)
    writer.add_image(prefix + "input", target[0], global_step)
    writer.add_image(prefix + "depth", torch.from_numpy(colorize_depth(1 / disp[0, 0].numpy())).permute(2, 0, 1),
                     global_step)
    writer.add_image(prefix + "flow",
                     torch.from_numpy(flow_to_color(forward[0][0].permute(1, 2, 0).numpy())).permute(2, 0, 1),
                     global_step)
    writer.add_image(prefix + "visibility", parsed.visibility[0], global_step)
    writer.add_image(prefix + "moving_mask", parsed.moving_mask[0].clamp(0, 1), global_step)


def evaluate_held_out(config: cfg.TrainConfig, nets: Nets, test_set: Dataset, writer: "SummaryWriter | None",
                      global_step: int, validation_set: Dataset | None = None) -> dict[str, Any]:
    """A stage end's evaluation on the held-out set: the synthetic protocol's metrics (with the moving
    mask's threshold chosen on validation_set where given), or on one's own footage the view-synthesis
    errors (also to TensorBoard, with pictures of a held-out snippet)."""
    networks = Networks(nets, (config.data.height, config.data.width))
    if config.data.source == "synthetic":
        return evaluate_networks(networks, test_set, config.data.batch_size, config.eval_batches,
                                 metric_depth=config.data.stereo, validation=validation_set,
                                 statistic=config.segmentation_statistic)
    result = video_protocol.evaluate_photometric(networks, test_set, config.data.batch_size, config.eval_batches)
    if writer is not None:
        for name, value in result["photometric"].items():
            writer.add_scalar(f"held_out/photometric_{name}", value, global_step)
        log_pictures(writer, nets, collate(test_set, [0]), global_step, prefix="held_out/")
    return result


def held_out_results(config: cfg.TrainConfig, results: Mapping[str, Any], train_set: Dataset, test_set: Dataset,
                     base: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """eval.json: the latest stage's evaluation, the baselines (``base`` where already computed),
    every stage's, the learning curve (synthetic world) and the protocol."""
    final = dict(list(results["stages"].values())[-1])
    if config.data.source == "synthetic":
        final["baselines"] = base or baselines(train_set, test_set)
        final["protocol"] = synthetic_protocol(config.data.stereo, config.segmentation_statistic)
        final["curve"] = list(results.get("curve", []))
    else:
        final["baselines"] = video_protocol.baselines(test_set, config.data.batch_size, config.eval_batches)
        final["protocol"] = dict(video_protocol.PROTOCOL)
    final["stages"] = dict(results["stages"])
    return final


CURVES_PNG = "curves.png"


def curve_due(stage: cfg.StageConfig, step: int, config: cfg.TrainConfig) -> bool:
    """Whether the step just finished (1-based) of a stage takes a learning-curve point inside the
    stage: every curve_every steps (the stage end has its own evaluation)."""
    every = config.curve_every
    return every is not None and step % every == 0 and step < stage.steps


def stage_ends(config: cfg.TrainConfig) -> list[tuple[int, str]]:
    """(global step at which each stage ends, its name)."""
    ends, total = [], 0
    for stage in config.stages:
        total += stage.steps
        ends.append((total, stage.name))
    return ends


def add_curve_point(results: dict[str, Any], writer: "SummaryWriter | None", stage: cfg.StageConfig, global_step: int,
                    metrics: Mapping[str, Mapping[str, float]]) -> None:
    """Keeps a held-out evaluation in results["curve"] (saved in the checkpoint, so a resumed run
    keeps the earlier points) and logs it as heldout/<task>/<metric>."""
    results.setdefault("curve", []).append({"stage": stage.name, "step": global_step, "metrics": metrics})
    if writer is not None:
        for task, values in metrics.items():
            for name, value in values.items():
                writer.add_scalar(f"heldout/{task}/{name}", value, global_step)


def write_curves(path: str, curve: Sequence[Mapping[str, Any]], base: Mapping[str, Mapping[str, float]] | None,
                 config: cfg.TrainConfig) -> None:
    """curves.png, replaced atomically (a run killed while it is written keeps the previous one)."""
    import cv2
    from .visualize import plot_curves

    ok, png = cv2.imencode(".png", plot_curves(curve, base, stage_ends(config))[..., ::-1])   # cv2 writes BGR
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(png.tobytes())
    os.replace(tmp, path)


def train(config: cfg.TrainConfig, out_dir: str, resume: bool = False, progress: bool = True) -> dict[str, Any]:
    """Runs every stage of the configuration, resuming from out_dir/checkpoint.pt if asked.
    Returns the evaluation dict (also written to out_dir/eval.json on rank 0)."""
    cfg.validate(config)
    distributed = dist.is_available() and "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1
    rank, world = 0, 1
    if distributed:
        if not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        rank, world = dist.get_rank(), dist.get_world_size()
    writer_rank = rank == 0
    if config.threads:
        torch.set_num_threads(config.threads)
    ckpt_path = os.path.join(out_dir, CHECKPOINT)
    state = None
    if resume:   # an unusable or incompatible checkpoint stops before any work
        if not os.path.exists(ckpt_path):
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        state = load_checkpoint(ckpt_path, config)
    torch.manual_seed(config.seed)
    os.makedirs(out_dir, exist_ok=True)
    nets = build_networks(config)
    train_set, test_set = build_datasets(config)
    if config.data.stereo:   # refused before any work where the stereo terms could not teach DepthNet
        sample = train_set[0]
        cfg.check_stereo_reach(config, sample["K"], sample["baseline"], sample["target"].shape[-1])
    validation_set = build_validation_set(config) if writer_rank else None
    stage_index, step, results, optimizer_state = 0, 0, {"stages": {}, "curve": []}, None
    if state is not None:
        for name, net in nets.items():
            net.load_state_dict(state["networks"][name])
        stage_index, step, results = state["stage_index"], state["step"], state["results"]
        results.setdefault("curve", [])   # a checkpoint of a version without learning curves
        optimizer_state = state["optimizer"]
        torch.set_rng_state(state["torch_rng"])
        np.random.set_state(state["numpy_rng"])
    if writer_rank:
        cfg.save(config, os.path.join(out_dir, "config.json"))
    writer = make_writer(out_dir, writer_rank)
    def checkpoint(stage_index, step, optimizer):
        if writer_rank:
            save_checkpoint(ckpt_path, {
                "config": cfg.to_dict(config), "stage_index": stage_index, "step": step, "results": results,
                "networks": {k: v.state_dict() for k, v in nets.items()},
                "optimizer": optimizer.state_dict() if optimizer is not None else None,
                "torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state(),
            })
        if distributed:
            dist.barrier()

    curves = test_set is not None and writer_rank and config.data.source == "synthetic"
    base = None   # the baselines, computed once at the first stage end that draws them

    global_offset = sum(s.steps for s in config.stages[:stage_index])
    if curves and not results["curve"] and config.curve_every is not None:   # the untrained networks: step 0
        add_curve_point(results, writer, config.stages[0], 0, evaluate_held_out(config, nets, test_set, None, 0))
    while stage_index < len(config.stages):
        stage = config.stages[stage_index]
        trainable = stage_networks(nets, stage)
        wrapped = dict(nets)
        if distributed:   # the networks this stage trains synchronise their gradients
            from torch.nn.parallel import DistributedDataParallel as DDP
            wrapped.update({n: DDP(nets[n]) for n in trainable})
        optimizer = make_optimizer(nets, trainable, stage)
        if optimizer_state is not None:
            optimizer.load_state_dict(optimizer_state)
            optimizer_state = None
        bar = ProgressBar(stage.name, stage.steps, "it", progress and writer_rank, initial=step)
        skipped = 0
        while step < stage.steps:
            batch = collate(train_set, batch_indices(step, config.data.batch_size, len(train_set), config.seed,
                                                     stage_index, rank, world))
            total, terms, bad = train_step(nets, wrapped, trainable, optimizer, batch, stage, config, step)
            if bad:
                # bf16: the update was skipped, as torch.amp.GradScaler does, so the weights stay finite
                # (seen with oneDNN's bf16 backward of the 1x1 deepest levels at tiny image sizes).
                skipped += 1
                if skipped > MAX_SKIPPED_STEPS:
                    raise NonFiniteLoss(f"{skipped} bf16 steps with non-finite gradients (last at stage "
                                        f"{stage.name!r}, step {step}, in {bad[:3]}); use --precision fp32")
            step += 1
            term_values = {k: float(v.detach()) for k, v in terms.as_dict().items()}
            bar.update(step, f"loss {float(total.detach()):.4f} "
                             + " ".join(f"{k} {v:.3f}" for k, v in term_values.items() if v != 0))
            g = global_offset + step
            if writer is not None and (step % config.log_every == 0 or step == stage.steps):
                writer.add_scalar("loss/total", float(total.detach()), g)
                for k, v in term_values.items():
                    writer.add_scalar(f"loss/{k}", v, g)
                writer.add_scalar("lr", stage.lr, g)
            if writer is not None and step % config.image_every == 0:
                log_pictures(writer, nets, batch, g)
            if curves and curve_due(stage, step, config):
                add_curve_point(results, writer, stage, g, evaluate_held_out(config, nets, test_set, None, g))
                stage_networks(nets, stage)   # the evaluation put every network in eval mode
            if step % config.checkpoint_every == 0 and step < stage.steps:
                checkpoint(stage_index, step, optimizer)
        bar.close()
        if test_set is not None and writer_rank:
            results["stages"][stage.name] = evaluate_held_out(config, nets, test_set, writer,
                                                              global_offset + stage.steps, validation_set)
            if config.data.source != "synthetic":   # a long run on one's footage shows each stage's result
                with open(os.path.join(out_dir, "eval.json"), "w") as f:
                    json.dump(held_out_results(config, results, train_set, test_set), f, indent=2)
        if curves:
            add_curve_point(results, writer, stage, global_offset + stage.steps, results["stages"][stage.name])
            base = base or baselines(train_set, test_set)
            write_curves(os.path.join(out_dir, CURVES_PNG), results["curve"], base, config)
        global_offset += stage.steps
        stage_index, step = stage_index + 1, 0
        checkpoint(stage_index, 0, None)
    if writer is not None:
        writer.close()
    if test_set is None or not writer_rank:
        return results
    final = held_out_results(config, results, train_set, test_set, base)
    with open(os.path.join(out_dir, "eval.json"), "w") as f:
        json.dump(final, f, indent=2)
    (print_results if config.data.source == "synthetic" else video_protocol.print_results)(final)
    return final
