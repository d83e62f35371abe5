"""The training of EPC++: one optimisation step of a stage of Algorithm 1 and the loop over the
stages (checkpoints, exact resume, TensorBoard, held-out evaluation at every stage end, DDP).

``train(config, out_dir)`` runs every stage of a configuration (epc.config) and returns the
evaluation dict; ``python -m epc.train`` is its command line. The run directory receives
config.json, checkpoint.pt (atomic, epc.runs), TensorBoard events (every loss term, the learning
rate, pictures of the input, depth, flow, V and S) and eval.json, by data source (Evaluation):

- the synthetic world: the held-out protocol at every stage end and the learning curves: held-out
  metrics before the first step, at every stage end and every curve_every steps (eval.json
  "curve", TensorBoard heldout/<task>/<metric>, curves.png);
- one's own footage: the held-out frames' view-synthesis errors at every stage end;
- KITTI raw: at the end, the depth of the Eigen test split where data.root holds it (else one line
  says how to score the run later with ``python -m epc.eval depth``).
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
from .atomic import atomic_write
from .data.base import stack_samples, to_chw
from .data.io import DataFileError
from .geometry import pose_vec_to_mat
from .losses import LossTerms, LossWeights, needed_networks, needs_source_depth, snippet_losses
from .progress import ProgressBar
from .protocols.benchmarks import KITTI_DEPTH_GT_CACHE, print_result, score_depth
from .protocols.files import EvalInputError
from .protocols.synthetic import baselines, evaluate_networks, print_results, protocol as synthetic_protocol
from .protocols import video as video_protocol
from .runs import (CHECKPOINT, CheckpointError, Networks, build_datasets, build_networks, build_validation_set,
                   check_resumable, load_checkpoint, save_checkpoint, saved_config)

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
    """The batch of the samples at ``indices``."""
    return stack_samples([dataset[i] for i in indices])


def stage_weights(stage: cfg.StageConfig, config: cfg.TrainConfig) -> LossWeights:
    """The stage's LossWeights: its named weights, plus the stereo weights in depth stages."""
    named = {**vars(stage.weights), **vars(config.stereo_weights)}
    weights = LossWeights(**{name: float(value) for name, value in named.items()})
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

    modes = {name: net.training for name, net in nets.items()}
    for net in nets.values():   # eval mode: a picture must not move DepthNet's batch-norm statistics (stereo)
        net.eval()
    with torch.no_grad():
        target, source = batch["target"][:1], batch["sources"][:1, 1]
        disp = nets["depth"](target)[0][:, :1]
        forward, backward = nets["flow"].forward_both(target, source)
        vec = nets["motion"](torch.cat([target, batch["sources"][:1, 0], source], 1))
        parsed = parse_motion(1 / disp, 1 / nets["depth"](source)[0][:, :1], forward[0], backward[0], batch["K"][:1],
                              pose_vec_to_mat(vec[:, 1]), 0.01)
    for name, net in nets.items():
        net.train(modes[name])
    writer.add_image(prefix + "input", target[0], global_step)
    writer.add_image(prefix + "depth", to_chw(colorize_depth(1 / disp[0, 0].numpy())), global_step)
    writer.add_image(prefix + "flow", to_chw(flow_to_color(forward[0][0].permute(1, 2, 0).numpy())), global_step)
    writer.add_image(prefix + "visibility", parsed.visibility[0], global_step)
    writer.add_image(prefix + "moving_mask", parsed.moving_mask[0].clamp(0, 1), global_step)


CURVES_PNG = "curves.png"
EVAL_JSON = "eval.json"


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
    atomic_write(path, png.tobytes())


def write_json(path: str, result: Mapping[str, Any]) -> None:
    """eval.json, replaced whole: a reader during a run finds the previous stage's or this one's."""
    atomic_write(path, json.dumps(result, indent=2))


def network_view(config: cfg.TrainConfig, nets: Nets) -> Networks:
    """The networks as the evaluations run them: eval mode, no gradient, at the training size."""
    return Networks(nets, (config.data.height, config.data.width))


def evaluate_kitti_depth(config: cfg.TrainConfig, nets: Nets, out_dir: str, gt_cache: str | None = KITTI_DEPTH_GT_CACHE
                         ) -> dict[str, Any] | None:
    """A KITTI run's end: its depth on the Eigen test split (the shipped list, GT from the Velodyne
    scans) under data.root, scored by epc.protocols.benchmarks.score_depth as `epc.eval depth
    --checkpoint` scores it (median-scaled; a stereo run's metric depth not); writes eval.json
    ({"depth": metrics, "benchmark", "protocol", "counts"}), prints the table and returns eval.json's
    dict. Where the split's files are not under data.root, one line says so and how to score the run
    later, and it returns None: the run itself has succeeded."""
    root, stereo = config.data.root, config.data.stereo
    try:
        result = score_depth(root, nets=network_view(config, nets), median_scaling=not stereo, split_file=None,
                             gt_cache=gt_cache)
    except (EvalInputError, DataFileError, OSError) as e:   # a missing or unreadable file names itself
        print(f"epc.train: no depth evaluation ran: the Eigen test split (epc/data/splits/eigen/test_files.txt) "
              f"is not under data.root {root}: {e}; score the run later with "
              f"python -m epc.eval depth --checkpoint {out_dir} --data-root KITTI_RAW")
        return None
    result["protocol"]["predictions"] = (f"the run's networks at {config.data.height}x{config.data.width} (eval mode, "
                                         "no gradient) at the end of training, resized to the GT size")
    if stereo:
        result["protocol"]["run_depth"] = "metric (a stereo run, data.stereo): scored without median scaling"
    final = {"depth": result["metrics"], "benchmark": result["benchmark"], "protocol": result["protocol"],
             "counts": result["counts"]}
    write_json(os.path.join(out_dir, EVAL_JSON), final)
    print_result(result)
    return final


class Evaluation:
    """What a run evaluates, chosen once from its data source (choose_evaluation). This one:
    nothing (the DDP ranks but the first, which writes and evaluates)."""
    curves = False   # whether the run takes held-out learning-curve points (curve_every, step 0)

    def curve_point(self, run: "Run", stage: cfg.StageConfig, global_step: int) -> None:
        """A learning-curve point of the networks as they are at global_step (with curves only)."""
        raise NotImplementedError

    def stage_end(self, run: "Run", stage: cfg.StageConfig, global_step: int) -> None:
        """The evaluation at the end of a stage, before its last checkpoint."""

    def finish(self, run: "Run") -> dict[str, Any]:
        """Once the last stage is done: eval.json written and the results printed; returns the run's
        evaluation dict (here the results the checkpoint keeps)."""
        return run.results


class SyntheticEvaluation(Evaluation):
    """The synthetic world: the held-out protocol (epc.protocols.synthetic) at every stage end (the
    moving mask's threshold chosen on the validation worlds) and on the learning curve; curves.png
    at every stage end, eval.json at the end."""
    curves = True

    def __init__(self) -> None:
        self.base = None   # the baselines, computed once at the first stage end that draws them

    def held_out(self, run: "Run", validation: Dataset | None = None) -> dict[str, Any]:
        """The protocol's metrics of the networks on the held-out worlds."""
        c = run.config
        return evaluate_networks(network_view(c, run.nets), run.test_set, c.data.batch_size, c.eval_batches,
                                 metric_depth=c.data.stereo, validation=validation, statistic=c.segmentation_statistic)

    def curve_point(self, run: "Run", stage: cfg.StageConfig, global_step: int) -> None:
        add_curve_point(run.results, run.writer, stage, global_step, self.held_out(run))

    def stage_end(self, run: "Run", stage: cfg.StageConfig, global_step: int) -> None:
        run.results["stages"][stage.name] = self.held_out(run, run.validation_set)
        add_curve_point(run.results, run.writer, stage, global_step, run.results["stages"][stage.name])
        self.base = self.base or baselines(run.train_set, run.test_set)
        write_curves(os.path.join(run.out_dir, CURVES_PNG), run.results["curve"], self.base, run.config)

    def finish(self, run: "Run") -> dict[str, Any]:
        """eval.json: the latest stage's evaluation, the baselines, the protocol, the learning curve and
        every stage's evaluation."""
        c, results = run.config, run.results
        final = dict(list(results["stages"].values())[-1])
        final["baselines"] = self.base or baselines(run.train_set, run.test_set)
        final["protocol"] = synthetic_protocol(c.data.stereo, c.segmentation_statistic)
        final["curve"] = list(results.get("curve", []))
        final["stages"] = dict(results["stages"])
        write_json(os.path.join(run.out_dir, EVAL_JSON), final)
        print_results(final)
        return final


class FootageEvaluation(Evaluation):
    """One's own footage: the view-synthesis errors of the held-out frames (epc.protocols.video) at
    every stage end, also to TensorBoard with pictures of a held-out snippet; eval.json at every stage
    end (a long run shows each stage's result) and at the end."""

    def stage_end(self, run: "Run", stage: cfg.StageConfig, global_step: int) -> None:
        c = run.config
        result = video_protocol.evaluate_photometric(network_view(c, run.nets), run.test_set, c.data.batch_size,
                                                     c.eval_batches)
        if run.writer is not None:
            for name, value in result["photometric"].items():
                run.writer.add_scalar(f"heldout/photometric/{name}", value, global_step)
            log_pictures(run.writer, run.nets, collate(run.test_set, [0]), global_step, prefix="heldout/")
        run.results["stages"][stage.name] = result
        write_json(os.path.join(run.out_dir, EVAL_JSON), self.eval_json(run))

    def eval_json(self, run: "Run") -> dict[str, Any]:
        """The latest stage's evaluation, the identity baseline, the protocol and every stage's."""
        c, results = run.config, run.results
        final = dict(list(results["stages"].values())[-1])
        final["baselines"] = video_protocol.baselines(run.test_set, c.data.batch_size, c.eval_batches)
        final["protocol"] = dict(video_protocol.PROTOCOL)
        final["stages"] = dict(results["stages"])
        return final

    def finish(self, run: "Run") -> dict[str, Any]:
        final = self.eval_json(run)
        write_json(os.path.join(run.out_dir, EVAL_JSON), final)
        video_protocol.print_results(final)
        return final


class KittiDepthEvaluation(Evaluation):
    """KITTI raw: no held-out set while the run trains; at its end, its depth on the Eigen test split
    where data.root holds it (evaluate_kitti_depth)."""

    def finish(self, run: "Run") -> dict[str, Any]:
        return evaluate_kitti_depth(run.config, run.nets, run.out_dir, KITTI_DEPTH_GT_CACHE) or run.results


def choose_evaluation(config: cfg.TrainConfig, test_set: Dataset | None, writes: bool) -> Evaluation:
    """The data source's evaluation; only the process that writes the run's files evaluates."""
    if not writes:
        return Evaluation()
    if config.data.source == "kitti":
        return KittiDepthEvaluation()
    if test_set is None:
        return Evaluation()
    return SyntheticEvaluation() if config.data.source == "synthetic" else FootageEvaluation()


def join_process_group() -> tuple[bool, int, int]:
    """(distributed, rank, world size): a DDP group where WORLD_SIZE > 1, else one process."""
    if not (dist.is_available() and "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1):
        return False, 0, 1
    if not dist.is_initialized():   # gloo: the networks train on the CPU, whatever else the machine has
        dist.init_process_group("gloo")
    return True, dist.get_rank(), dist.get_world_size()


def read_resume_state(config: cfg.TrainConfig, path: str) -> dict[str, Any]:
    """The checkpoint a run continues; an unusable or incompatible one stops before any work."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"--resume: no checkpoint at {path}")
    state = load_checkpoint(path, config)
    check_resumable(state, saved_config(state["config"]), config)
    return state


def count_skipped(skipped: int, bad: Sequence[str], stage: cfg.StageConfig, step: int) -> int:
    """A stage's count of skipped bf16 updates after a step whose non-finite gradients are ``bad``;
    NonFiniteLoss once more than MAX_SKIPPED_STEPS were skipped."""
    if not bad:
        return skipped
    # bf16: the update was skipped, as torch.amp.GradScaler does, so the weights stay finite
    # (seen with oneDNN's bf16 backward of the 1x1 deepest levels at tiny image sizes).
    skipped += 1
    if skipped > MAX_SKIPPED_STEPS:
        raise NonFiniteLoss(f"{skipped} bf16 steps with non-finite gradients (last at stage "
                            f"{stage.name!r}, step {step}, in {bad[:3]}); use --precision fp32")
    return skipped


class Run:
    """One process's part of train(): the networks, the data, the TensorBoard writer, the results the
    checkpoints keep and the data source's evaluation. In a DDP group the first rank writes the files
    and evaluates; every rank trains and meets the others at each checkpoint."""
    nets: dict[str, nn.Module]          # set by build()
    train_set: Dataset
    test_set: Dataset | None
    validation_set: Dataset | None

    def __init__(self, config: cfg.TrainConfig, out_dir: str, progress: bool) -> None:
        self.config, self.out_dir = config, out_dir
        self.distributed, self.rank, self.world = join_process_group()
        self.writes = self.rank == 0
        self.progress = progress and self.writes
        if config.threads:
            torch.set_num_threads(config.threads)
        self.checkpoint_path = os.path.join(out_dir, CHECKPOINT)
        self.results: dict[str, Any] = {"stages": {}, "curve": []}
        self.writer: "SummaryWriter | None" = None
        self.evaluation = Evaluation()

    def build(self) -> None:
        """The networks (initialised from config.seed) and the data sets; a stereo run whose terms could
        not teach DepthNet is refused here, before any training."""
        config = self.config
        torch.manual_seed(config.seed)
        os.makedirs(self.out_dir, exist_ok=True)
        self.nets = build_networks(config)
        self.train_set, self.test_set = build_datasets(config)
        if config.data.stereo:
            sample = self.train_set[0]
            cfg.check_stereo_reach(config, sample["K"], sample["baseline"], sample["target"].shape[-1])
        self.validation_set = build_validation_set(config) if self.writes else None

    def resume(self, state: Mapping[str, Any]) -> tuple[int, int, dict[str, Any] | None]:
        """Takes a checkpoint's networks, results and random generators; returns where the run goes on:
        (stage index, step, optimizer state). A stage just finished that this run makes longer goes on
        from its last step, with the optimizer state it finished with."""
        for name, net in self.nets.items():
            net.load_state_dict(state["networks"][name])
        stage_index, step, self.results = state["stage_index"], state["step"], state["results"]
        self.results.setdefault("curve", [])   # a checkpoint saved without learning curves
        optimizer_state = state["optimizer"]
        saved = saved_config(state["config"])
        if stage_index > 0 and step == 0 and \
                self.config.stages[stage_index - 1].steps > saved.stages[stage_index - 1].steps:
            if state.get("finished_optimizer") is None:
                raise CheckpointError(f"{self.checkpoint_path}: keeps no optimizer state of its finished stage "
                                      f"{self.config.stages[stage_index - 1].name!r}, which cannot be made longer")
            stage_index, optimizer_state = stage_index - 1, state["finished_optimizer"]
            step = saved.stages[stage_index].steps
        torch.set_rng_state(state["torch_rng"])
        np.random.set_state(state["numpy_rng"])
        return stage_index, step, optimizer_state

    def start(self) -> None:
        """config.json, the TensorBoard writer, the data source's evaluation and, on a learning curve
        that has none yet, its point of the untrained networks (step 0)."""
        if self.writes:
            cfg.save(self.config, os.path.join(self.out_dir, "config.json"))
        self.writer = make_writer(self.out_dir, self.writes)
        self.evaluation = choose_evaluation(self.config, self.test_set, self.writes)
        if self.evaluation.curves and not self.results["curve"] and self.config.curve_every is not None:
            self.evaluation.curve_point(self, self.config.stages[0], 0)

    def checkpoint(self, stage_index: int, step: int, optimizer: torch.optim.Optimizer | None,
                   finished_optimizer: torch.optim.Optimizer | None = None) -> None:
        """checkpoint.pt of the run at (stage_index, step), written by the first rank; every rank waits
        for it. finished_optimizer: the state of the stage just finished, so that a continuation can
        make that stage longer."""
        if self.writes:
            save_checkpoint(self.checkpoint_path, {
                "config": cfg.to_dict(self.config), "stage_index": stage_index, "step": step, "results": self.results,
                "networks": {k: v.state_dict() for k, v in self.nets.items()},
                "optimizer": optimizer.state_dict() if optimizer is not None else None,
                "finished_optimizer": finished_optimizer.state_dict() if finished_optimizer is not None else None,
                "torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state(),
            })
        if self.distributed:
            dist.barrier()

    def wrap(self, trainable: Sequence[str]) -> dict[str, nn.Module]:
        """The networks as the forward pass sees them: where distributed, those the stage trains
        DDP-wrapped, so that they synchronise their gradients."""
        wrapped = dict(self.nets)
        if self.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP
            wrapped.update({n: DDP(self.nets[n]) for n in trainable})
        return wrapped

    def train_stage(self, stage_index: int, step: int, optimizer_state: Mapping[str, Any] | None) -> None:
        """Stage ``stage_index`` from ``step`` to its end: the optimisation steps, their logs, the
        learning-curve points and checkpoints inside the stage, then its evaluation and the checkpoint
        of its end (which keeps its optimizer state as finished_optimizer)."""
        config, stage = self.config, self.config.stages[stage_index]
        offset = sum(s.steps for s in config.stages[:stage_index])   # the global step at the stage's start
        trainable = stage_networks(self.nets, stage)
        wrapped = self.wrap(trainable)
        optimizer = make_optimizer(self.nets, trainable, stage)
        if optimizer_state is not None:
            optimizer.load_state_dict(optimizer_state)
        bar = ProgressBar(stage.name, stage.steps, "it", self.progress, initial=step)
        skipped = 0
        while step < stage.steps:
            batch = collate(self.train_set, batch_indices(step, config.data.batch_size, len(self.train_set),
                                                          config.seed, stage_index, self.rank, self.world))
            total, terms, bad = train_step(self.nets, wrapped, trainable, optimizer, batch, stage, config, step)
            skipped = count_skipped(skipped, bad, stage, step)
            step += 1
            self.log_step(bar, stage, step, offset + step, total, terms, batch)
            if self.evaluation.curves and curve_due(stage, step, config):
                self.evaluation.curve_point(self, stage, offset + step)
                stage_networks(self.nets, stage)   # the evaluation put every network in eval mode
            if step % config.checkpoint_every == 0 and step < stage.steps:
                self.checkpoint(stage_index, step, optimizer)
        bar.close()
        self.evaluation.stage_end(self, stage, offset + stage.steps)
        self.checkpoint(stage_index + 1, 0, None, optimizer)

    def log_step(self, bar: ProgressBar, stage: cfg.StageConfig, step: int, global_step: int, total: torch.Tensor,
                 terms: LossTerms, batch: Batch) -> None:
        """The progress line after a step; to TensorBoard the loss terms and the learning rate every
        log_every steps and at the stage end, pictures every image_every steps."""
        config, writer = self.config, self.writer
        term_values = {k: float(v.detach()) for k, v in terms.as_dict().items()}
        bar.update(step, f"loss {float(total.detach()):.4f} "
                         + " ".join(f"{k} {v:.3f}" for k, v in term_values.items() if v != 0))
        if writer is not None and (step % config.log_every == 0 or step == stage.steps):
            writer.add_scalar("loss/total", float(total.detach()), global_step)
            for k, v in term_values.items():
                writer.add_scalar(f"loss/{k}", v, global_step)
            writer.add_scalar("lr", stage.lr, global_step)
        if writer is not None and step % config.image_every == 0:
            log_pictures(writer, self.nets, batch, global_step)

    def finish(self) -> dict[str, Any]:
        """Closes the TensorBoard writer; the data source's final evaluation (eval.json, the table)."""
        if self.writer is not None:
            self.writer.close()
        return self.evaluation.finish(self)


def train(config: cfg.TrainConfig, out_dir: str, resume: bool = False, progress: bool = True) -> dict[str, Any]:
    """Runs every stage of the configuration, resuming from out_dir/checkpoint.pt if asked.
    Returns the evaluation dict (also written to out_dir/eval.json on rank 0)."""
    cfg.validate(config)
    run = Run(config, out_dir, progress)
    state = read_resume_state(config, run.checkpoint_path) if resume else None
    run.build()
    stage_index, step, optimizer_state = run.resume(state) if state is not None else (0, 0, None)
    run.start()
    while stage_index < len(config.stages):
        run.train_stage(stage_index, step, optimizer_state)
        stage_index, step, optimizer_state = stage_index + 1, 0, None
    return run.finish()
