"""The synthetic protocol: trained networks on held-out synthetic sequences, all
five tasks, with the metrics of :mod:`epc.metrics` (the same code as the real
benchmarks) and the trivial baselines beside them.

- depth: KITTI protocol without the Garg crop (the synthetic images have no
  car bonnet): per-image median scaling, 1e-3 < gt < 80 m (the sky is excluded);
  beside it the unscaled depth's abs_rel and scale_ratio, the median of gt / pred
  over every scored pixel (1 for a network that has learned metres: stereo).
- flow: EPE of F_{t->t+1} over all, non-occluded and occluded pixels (pooled
  over pixels, as Sintel), and over the visible pixels of moving objects
  (epe_moving), there also for the rigid flow of the learned depth and
  ego-motion (rigid_flow.epe_moving): a flow that copies the rigid flow has
  the rigid flow's error on the cars.
- odometry: 5-frame snippet ATE of the chained frame-to-frame poses.
- segmentation: ||M_d|| > metrics.SYNTHETIC_MOVING_THRESHOLD (0.5 m) of the HMP
  (depth median-scaled to metres first, so the threshold is in metres per
  frame; a stereo run's depth is metric and is taken as it is) against the
  moving objects, scores pooled over the pixels that the depth protocol scores
  (gt < 80 m). The sky is left out: it is rendered at a
  finite 1000 m that travels with the camera, so even the true depth, flow and
  pose give it ||M_d|| = the camera's step (about 1 m), and a perfect predictor
  would mark it moving.
- segmentation_calibrated: the moving mask a user gets without ground truth
  (epc.hmp.MovingMaskRule, which epc.predict applies): the configured statistic
  of the HMP, the depth and translation scaled by one number for the run (the
  validation worlds' median gt / pred; 1 for a stereo run), above the threshold
  with the best mIoU on the validation worlds.
"""
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

import epc_ops

from .. import metrics
from ..metrics import SEGMENTATION_STATISTICS
from ..geometry import chain_poses, interpolate_transform, invert_transform
from ..data.base import stack_samples
from ..data.synthetic import SyntheticSnippets
from ..hmp import MovingMaskRule, motion_statistic, scaled_inputs
from ..runs import Networks

DEPTH_CAP = 80.0


def protocol(metric_depth: bool = False, statistic: str = "motion") -> dict[str, Any]:
    """What eval.json says of the protocol (epc.train's and `epc.eval synthetic`'s); metric_depth: the
    segmentation and the metric steps take the network's depth in metres as it is (stereo runs);
    statistic: what the calibrated mask thresholds (SEGMENTATION_STATISTICS)."""
    depth_in_metres = "the network's metric depth, unscaled" if metric_depth else "depth median-scaled to metres"
    return {"depth": f"median scaling, {metrics.MIN_DEPTH:g} < gt < {DEPTH_CAP:g} m, no crop; abs_rel_unscaled and "
                     "scale_ratio (median of gt / pred over the scored pixels) without it",
            "flow": "EPE pooled over pixels (all, non-occluded, occluded; moving: the visible pixels of moving "
                    "objects, also for the rigid flow of the learned depth and ego-motion)",
            "odometry": "5-frame ATE of chained poses",
            "segmentation": f"HMP ||M_d|| > {metrics.SYNTHETIC_MOVING_THRESHOLD:g} m ({depth_in_metres}), "
                            f"pooled confusion matrix over the pixels with {metrics.MIN_DEPTH:g} < gt < {DEPTH_CAP:g} m",
            "segmentation_depth": "metric" if metric_depth else "median_scaled",
            "segmentation_calibrated": f"HMP {SEGMENTATION_STATISTICS[statistic]} > the threshold with the highest "
                                       "mIoU on the validation worlds (apart from the training and the held-out "
                                       "ones; 100 candidates, the statistic's quantiles 0.5-0.999 there), the depth "
                                       "and translation times one scale for the run, "
                                       + ("1 (metric depth)" if metric_depth else "the validation worlds' median "
                                          "gt / pred") + ": no held-out ground truth, the rule epc.predict draws",
            "moving_threshold": metrics.SYNTHETIC_MOVING_THRESHOLD}


PROTOCOL = protocol()


def scored_pixels(gt: np.ndarray) -> np.ndarray:
    """The pixels with depth ground truth inside the protocol's range (not the sky): depth and
    segmentation are scored there."""
    return (gt > metrics.MIN_DEPTH) & (gt < DEPTH_CAP)


def _median_scale(pred, gt):
    mask = scored_pixels(gt)
    return float(np.median(gt[mask]) / np.median(pred[mask])) if mask.any() else 1.0


def moving_mask(depth_t: torch.Tensor, depth_next: torch.Tensor, flow_ts: torch.Tensor, flow_st: torch.Tensor,
                K: torch.Tensor, T_next: torch.Tensor, threshold: float = metrics.SYNTHETIC_MOVING_THRESHOLD
                ) -> np.ndarray:
    """The protocol's moving mask of one frame, (H, W) bool: the HMP's ||M_d|| > threshold of metric
    inputs: depths (1, 1, H, W) in metres, flows (1, 2, H, W) t->t+1 and t+1->t, K (3, 3) and
    T_next = T_{t->t+1} (1, 4, 4) with its translation in metres."""
    return motion_statistic("motion", depth_t, depth_next, flow_ts, flow_st, K[None], T_next)[0, 0].numpy() > threshold


def candidate_thresholds(values: np.ndarray, count: int = 100) -> np.ndarray:
    """The thresholds a calibration tries: quantiles 0.5 to 0.999 of the statistic's values (a mask that
    marks half the pixels or more cannot have the best mIoU where few pixels move)."""
    return np.unique(np.quantile(values, np.linspace(0.5, 0.999, count))) if values.size else np.zeros(1)


def segmentation_at(motion: np.ndarray, moving_gt: np.ndarray, threshold: float) -> dict[str, float]:
    """The protocol's scores of the mask motion > threshold (pooled pixels: 1-D arrays)."""
    return segmentation_over_thresholds(motion, moving_gt, [threshold])[0]


def segmentation_over_thresholds(motion: np.ndarray, moving_gt: np.ndarray, thresholds: Sequence[float]
                                 ) -> list[dict[str, float]]:
    """The protocol's scores of the masks motion > t for each threshold t (pooled pixels: 1-D arrays),
    counted from the sorted values of each class: one sort, not a pass over the pixels a threshold."""
    moving, static = np.sort(motion[moving_gt]), np.sort(motion[~moving_gt])
    scores = []
    for t in thresholds:
        hits, false_alarms = (v.size - np.searchsorted(v, t, "right") for v in (moving, static))
        confusion = metrics.ConfusionMatrix(2)
        confusion.matrix[:] = [[static.size - false_alarms, false_alarms], [moving.size - hits, hits]]
        scores.append(_segmentation(confusion))
    return scores


def calibrate_threshold(motion: np.ndarray, moving_gt: np.ndarray, grid: Sequence[float] | None = None
                        ) -> tuple[float, dict[str, float]]:
    """(the threshold of the grid (default candidate_thresholds) whose mask scores the highest mIoU, its
    scores) on pooled pixels."""
    grid = [float(t) for t in (candidate_thresholds(motion) if grid is None else grid)]
    best = max(zip(segmentation_over_thresholds(motion, moving_gt, grid), grid), key=lambda st: st[0]["miou"])
    return best[1], best[0]


# The segmentation's inputs that `evaluate_networks(truth=...)` can take from the ground truth.
SEGMENTATION_INPUTS = ("depth", "pose", "flow")


def segmentation_truth(names: Sequence[str]) -> tuple[str, ...]:
    """The names (empty ones dropped), checked against SEGMENTATION_INPUTS (ValueError naming them)."""
    names = tuple(n for n in names if n)
    unknown = [n for n in names if n not in SEGMENTATION_INPUTS]
    if unknown:
        raise ValueError(f"truth: expected some of {', '.join(SEGMENTATION_INPUTS)}, got {', '.join(unknown)}")
    return names


SegmentationInput = torch.Tensor | tuple[torch.Tensor, ...]   # a pose (1, 4, 4), or both frames' depths / flows


def toward_truth(name: str, learned: SegmentationInput, true: SegmentationInput,
                 error_scale: float) -> SegmentationInput:
    """A segmentation input (of SEGMENTATION_INPUTS, as evaluate_networks holds it) with its error
    against the ground truth scaled by error_scale (0: the truth, 1: unchanged): depths geometrically,
    true * (learned / true) ** error_scale (relative errors scale), flows linearly, the pose by
    geometry.interpolate_transform (translation error and rotation-error angle)."""
    if name == "depth":
        return tuple(t * (l / t) ** error_scale for l, t in zip(learned, true))
    if name == "flow":
        return tuple(t + error_scale * (l - t) for l, t in zip(learned, true))
    if name == "pose":
        return interpolate_transform(true, learned, error_scale)
    raise ValueError(f"name: expected one of {', '.join(SEGMENTATION_INPUTS)}, got {name!r}")


def evaluate_networks(nets: Networks, dataset: SyntheticSnippets, batch_size: int = 4, max_batches: int | None = None,
                      moving_threshold: float = metrics.SYNTHETIC_MOVING_THRESHOLD,
                      truth: Sequence[str] = (), error_scale: float = 1.0, metric_depth: bool = False,
                      validation: SyntheticSnippets | None = None, statistic: str = "motion",
                      calibrated_values: dict[tuple[int, int], np.ndarray] | None = None
                      ) -> dict[str, dict[str, float]]:
    """All metrics of the networks (an epc.runs.Networks, which puts them in eval mode) on a
    SyntheticSnippets dataset. Returns the eval.json layout.

    truth: segmentation inputs (of SEGMENTATION_INPUTS) that the HMP takes from the ground truth
    instead of the networks (both frames' depth, T_{t->t+1}, both flows), to see which input limits
    the moving mask; the other tasks are scored as always.
    error_scale: the other inputs moved toward the ground truth so that their errors are this times
    the networks' (toward_truth): how much better the networks must be for the mask to pass.
    metric_depth: the segmentation and the metric steps take the depth as metres without median
    scaling (a stereo run's; protocol(metric_depth) says so).
    validation: worlds apart from the training and the held-out ones on which the calibrated mask is
    chosen: a hmp.MovingMaskRule of `statistic` (of SEGMENTATION_STATISTICS) whose scale is 1 for
    metric depth, else the validation worlds' scale_ratio, and whose threshold has the highest mIoU
    there (calibrate_threshold). The rule needs no held-out ground truth (epc.predict applies it to
    any footage); its scores on `dataset` are "segmentation_calibrated", beside the fixed threshold's
    per-image median-scaled "segmentation". calibrated_values: a dict that receives the rule's (H, W)
    statistic of every frame of `dataset`, keyed (sequence, frame); its mask is statistic > threshold."""
    if statistic not in SEGMENTATION_STATISTICS:
        raise ValueError(f"statistic: expected one of {', '.join(SEGMENTATION_STATISTICS)}, got {statistic!r}")
    if not (error_scale >= 0 and math.isfinite(error_scale)):
        raise ValueError(f"error_scale: expected a finite number >= 0, got {error_scale}")
    kwargs = dict(batch_size=batch_size, max_batches=max_batches, moving_threshold=moving_threshold,
                  truth=segmentation_truth(truth), error_scale=error_scale, metric_depth=metric_depth)
    if validation is None:
        return _evaluate(nets, dataset, **kwargs)[0]
    on_validation, validation_frames = _evaluate(nets, validation, **kwargs)
    scale = 1.0 if metric_depth else on_validation["depth"]["scale_ratio"]
    values, moving_gt = _calibration_values(validation_frames, statistic, scale, truth, error_scale)
    threshold, chosen = calibrate_threshold(values, moving_gt)
    rule = MovingMaskRule(statistic, threshold, scale)   # what eval.json keeps of it: threshold and scale
    result, frames = _evaluate(nets, dataset, **kwargs)
    values, moving_gt = _calibration_values(frames, statistic, scale, truth, error_scale, calibrated_values)
    result["segmentation_calibrated"] = {**segmentation_at(values, moving_gt, threshold), "threshold": threshold,
                                         "validation_miou": chosen["miou"], "scale": rule.scale}
    return result


def _evaluate(nets, dataset, batch_size, max_batches, moving_threshold, truth, error_scale, metric_depth):
    """(evaluate_networks' dict without the calibrated mask, the segmentation inputs of every frame:
    _SegmentationFrame)."""
    frames = []
    depth_acc, unscaled_acc, ratios = metrics.MeanAccumulator(), metrics.MeanAccumulator(), []
    flows, rigid_flows = _FlowSplits(), _FlowSplits()
    confusion = metrics.ConfusionMatrix(2)
    step_poses = {}   # (sequence, frame) -> T_{frame -> frame+1}
    metric_steps = {}  # the same with the translation in metres (the target image's depth scale)
    n = len(dataset)
    batches = range(0, n, batch_size)
    if max_batches is not None:
        batches = list(batches)[:max_batches]
    for start in batches:
        items = [dataset[k] for k in range(start, min(n, start + batch_size))]
        batch = stack_samples(items)
        target, sources = batch["target"], batch["sources"]
        depth = nets.depth(torch.cat([target, sources[:, 1]]))
        depth_t, depth_next = depth[:len(items)], depth[len(items):]
        poses = nets.poses(target, sources[:, 0], sources[:, 1]).float()
        flow_ts, flow_st = nets.flows(target, sources[:, 1])
        rigid = epc_ops.rigid_flow(depth_t, batch["K"], poses[:, 1].float())[0]   # scale-free: depth and pose agree
        for b, item in enumerate(items):
            gt, pred = item["depth_gt"][0].numpy(), depth_t[b, 0].numpy()
            scored = scored_pixels(gt)
            depth_acc.add(metrics.eval_depth_kitti(gt, pred, median_scaling=True, cap=DEPTH_CAP, garg_crop=False))
            unscaled_acc.add(metrics.eval_depth_kitti(gt, pred, median_scaling=False, cap=DEPTH_CAP, garg_crop=False))
            ratios.append(gt[scored] / pred[scored])
            flow_gt, occlusion, moving_gt = (item["flow_gt"].numpy(), item["occlusion_gt"][0].numpy(),
                                             item["moving_gt"][0].numpy() > 0.5)
            flows.add(flow_gt, occlusion, flow_ts[b].numpy(), moving_gt)
            rigid_flows.add_region("moving", flow_gt, visible(moving_gt, occlusion), rigid[b].numpy())
            k, i = int(item["sequence"]), int(item["frame"])
            step_poses[(k, i)] = poses[b, 1].numpy()                       # T_{i -> i+1}
            step_poses.setdefault((k, i - 1), invert_transform(poses[b:b + 1, 0])[0].numpy())  # T_{i-1 -> i}
            # The paper's moving objects: the HMP's unexplained motion, depths and translation in metres
            # by this image's median scaling.
            scale = 1.0 if metric_depth else _median_scale(pred, gt)
            metric_steps[(k, i)] = _metric_pose(poses[b:b + 1, 1], scale)[0].numpy()
            metric_steps.setdefault((k, i - 1), invert_transform(_metric_pose(poses[b:b + 1, 0], scale))[0].numpy())
            frame = _SegmentationFrame(
                k, i, (depth_t[b:b + 1], depth_next[b:b + 1], flow_ts[b:b + 1], flow_st[b:b + 1], item["K"][None],
                       poses[b:b + 1, 1]), _true_inputs(dataset, item) if truth or error_scale != 1.0 else None,
                moving_gt, scored)
            motion = motion_statistic("motion", *frame.inputs(scale, truth, error_scale))[0, 0].numpy()
            confusion.add(moving_gt, motion > moving_threshold, scored)
            frames.append(frame)
    result = {
        "depth": {**_pick(depth_acc.result(), DEPTH_METRICS), "abs_rel_unscaled": unscaled_acc.result()["abs_rel"],
                  "scale_ratio": _scale_ratio(ratios)},
        "flow": flows.result(),
        "rigid_flow": {"epe_moving": rigid_flows.result()["epe_moving"]},
        "odometry": {**_odometry(dataset, step_poses), **_step_errors(dataset, metric_steps)},
        "segmentation": _segmentation(confusion),
    }
    return result, frames


class _SegmentationFrame:
    """One frame's HMP inputs as the networks give them (network units; motion_statistic's order),
    the ground truth's where asked (metres), its moving objects and its scored pixels."""

    def __init__(self, sequence, frame, learned, true, moving_gt, scored):
        self.sequence, self.frame, self.learned, self.true = sequence, frame, learned, true
        self.moving_gt, self.scored = moving_gt, scored

    def inputs(self, scale, truth, error_scale):
        """motion_statistic's inputs: the learned ones scaled to metres by scale, those named in truth
        taken from the ground truth, the others moved toward it by error_scale (toward_truth)."""
        depth_t, depth_next, flow_ts, flow_st, K, T = scaled_inputs(scale, *self.learned)
        if self.true is None:
            return depth_t, depth_next, flow_ts, flow_st, K, T
        seg = {"depth": (depth_t, depth_next), "pose": T, "flow": (flow_ts, flow_st)}
        seg = {t: self.true[t] if t in truth else toward_truth(t, seg[t], self.true[t], error_scale) for t in seg}
        return (*seg["depth"], *seg["flow"], K, seg["pose"])


def _true_inputs(dataset, item):
    """The ground truth of a sample's segmentation inputs, as _SegmentationFrame.inputs takes them."""
    k, i = int(item["sequence"]), int(item["frame"])
    seq = dataset.sequences[k]
    return {"depth": (item["depth_gt"][None], seq["depth"][i + 1][None]),
            "pose": torch.from_numpy(_true_step(dataset, k, i)).float()[None],
            "flow": (item["flow_gt"][None], seq["flow_backward"][i][None])}


def _calibration_values(frames, statistic, scale, truth, error_scale, maps=None):
    """(the statistic over the scored pixels of every frame, pooled; the moving ground truth there);
    maps: a dict that receives each frame's (H, W) statistic."""
    values, labels = [], []
    for frame in frames:
        value = motion_statistic(statistic, *frame.inputs(scale, truth, error_scale))[0, 0].numpy()
        values.append(value[frame.scored]), labels.append(frame.moving_gt[frame.scored])
        if maps is not None:
            maps[(frame.sequence, frame.frame)] = value
    return _pooled(values), _pooled(labels)


DEPTH_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def _pooled(arrays):
    """The per-image 1-D arrays as one."""
    return np.concatenate(arrays) if arrays else np.zeros(0)


def _scale_ratio(ratios):
    """The median of gt / pred over the scored pixels of every image (NaN where none was scored)."""
    ratios = _pooled(ratios)
    return float(np.median(ratios)) if ratios.size else math.nan


def _segmentation(confusion):
    """The pooled scores, with each class's IoU named (class 0 = static, 1 = moving)."""
    scores = confusion.scores()
    return {**_pick(scores, ("pixel_acc", "mean_acc", "miou", "fwiou")), "iou_static": float(scores["iou_0"]),
            "iou_moving": float(scores["iou_1"])}


def _metric_pose(T, scale):
    T = T.clone()
    T[:, :3, 3] *= scale
    return T


def _pick(d, keys):
    return {k: float(d[k]) for k in keys}


def _odometry(dataset, step_poses):
    """5-frame ATE over every sequence, chaining the frame-to-frame poses (camera-to-world)."""
    trajectories = []
    for k, seq in enumerate(dataset.sequences):
        steps = []   # the steps from frame 0 on, up to the first one the evaluation did not see
        for i in range(seq["poses"].shape[0] - 1):
            if (k, i) not in step_poses:
                break
            steps.append(step_poses[(k, i)])
        trajectories.append(chain_poses(steps))
    return _pooled_ate(dataset, trajectories)


def _true_step(dataset, k, i):
    P = dataset.sequences[k]["poses"].double()
    return (torch.linalg.inv(P[i + 1]) @ P[i]).numpy()   # T_{i -> i+1} of camera-to-world poses


def _step_errors(dataset, metric_steps):
    """metrics.step_errors over the steps T_{i -> i+1} of every sequence that the evaluation saw."""
    keys = [(k, i) for k, i in sorted(metric_steps) if 0 <= i < dataset.sequences[k]["poses"].shape[0] - 1]
    true = np.stack([_true_step(dataset, k, i) for k, i in keys]) if keys else np.zeros((0, 4, 4))
    est = np.stack([metric_steps[key] for key in keys]) if keys else np.zeros((0, 4, 4))
    return metrics.step_errors(true, est)


def _pooled_ate(dataset, trajectories):
    """ate_mean / ate_std over the snippets of all sequences (per-sequence results combined)."""
    means, stds, counts = [], [], []
    for seq, est in zip(dataset.sequences, trajectories):
        if est.shape[0] < metrics.ATE_SNIPPET_LEN:
            continue
        r = metrics.ate_5frame_sequence(seq["poses"].double().numpy()[:est.shape[0]], est)
        means.append(r["ate_mean"]), stds.append(r["ate_std"]), counts.append(r["n_snippets"])
    if not counts:
        return {"ate_mean": float("nan"), "ate_std": float("nan")}
    m, s, n = np.array(means), np.array(stds), np.array(counts)
    mean = float((m * n).sum() / n.sum())
    var = float((n * (s ** 2 + (m - mean) ** 2)).sum() / n.sum())
    return {"ate_mean": mean, "ate_std": math.sqrt(var)}


def visible(moving: np.ndarray, occlusion: np.ndarray) -> np.ndarray:
    """The moving objects' pixels that are not occluded in the next frame, where epe_moving is scored."""
    return moving & (occlusion <= 0.5)


class _FlowSplits:
    """EPE pooled over the pixels of all images, for all / non-occluded / occluded pixels and, where
    the moving objects are given, their visible pixels ("moving")."""

    def __init__(self):
        self.sums = {k: [0.0, 0.0] for k in ("all", "noc", "occ", "moving")}

    def add(self, gt, occlusion, pred, moving=None):
        occluded = occlusion > 0.5
        for name, valid in (("all", np.ones_like(occluded)), ("noc", ~occluded), ("occ", occluded)):
            self.add_region(name, gt, valid, pred)
        if moving is not None:
            self.add_region("moving", gt, visible(moving, occlusion), pred)

    def add_region(self, name, gt, valid, pred):
        if valid.any():
            r = metrics.flow_errors(gt, valid, pred)
            self.sums[name][0] += r["epe"] * r["n"]
            self.sums[name][1] += r["n"]

    def result(self):
        return {f"epe_{k}": (s / c if c else float("nan")) for k, (s, c) in self.sums.items()}


def baselines(train_dataset: SyntheticSnippets, test_dataset: SyntheticSnippets) -> dict[str, dict[str, float]]:
    """Constant depth (the training median), zero flow, identity pose, all-static mask."""
    train_depth = torch.cat([s["depth"].flatten() for s in train_dataset.sequences])
    median = float(train_depth[(train_depth > metrics.MIN_DEPTH) & (train_depth < DEPTH_CAP)].median())
    depth_acc, ratios = metrics.MeanAccumulator(), []
    flows = _FlowSplits()
    confusion = metrics.ConfusionMatrix(2)
    for n in range(len(test_dataset)):
        item = test_dataset[n]
        gt, moving_gt = item["depth_gt"][0].numpy(), item["moving_gt"][0].numpy() > 0.5
        # No median scaling: the constant is already in metres.
        depth_acc.add(metrics.eval_depth_kitti(gt, np.full_like(gt, median), median_scaling=False, cap=DEPTH_CAP,
                                                garg_crop=False))
        ratios.append(gt[scored_pixels(gt)] / median)
        flows.add(item["flow_gt"].numpy(), item["occlusion_gt"][0].numpy(), np.zeros_like(item["flow_gt"].numpy()),
                  moving_gt)
        confusion.add(moving_gt, np.zeros_like(gt, dtype=bool), scored_pixels(gt))
    identity = [np.repeat(np.eye(4)[None], seq["poses"].shape[0], 0) for seq in test_dataset.sequences]
    depth = _pick(depth_acc.result(), DEPTH_METRICS)
    return {
        "depth": {**depth, "abs_rel_unscaled": depth["abs_rel"], "scale_ratio": _scale_ratio(ratios)},
        "flow": flows.result(),
        "odometry": {**_pooled_ate(test_dataset, identity),
                     **_step_errors(test_dataset, {(k, i): np.eye(4) for k, seq in enumerate(test_dataset.sequences)
                                                   for i in range(seq["poses"].shape[0] - 1)})},
        "segmentation": _segmentation(confusion),
    }


def print_results(result: dict[str, Any]) -> None:
    """The results table of a synthetic run: the final networks, the baselines and each flow stage's
    evaluation (the eval.json layout of epc.train)."""
    rows = [("depth", "abs_rel"), ("depth", "sq_rel"), ("depth", "rmse"), ("depth", "rmse_log"), ("depth", "a1"),
            ("depth", "a2"), ("depth", "a3"), ("flow", "epe_all"), ("flow", "epe_noc"), ("flow", "epe_occ"),
            ("flow", "epe_moving"), ("rigid_flow", "epe_moving"),
            ("odometry", "ate_mean"), ("odometry", "ate_std"), ("odometry", "step_error_median"),
            ("odometry", "step_ratio_p10"), ("odometry", "step_ratio_p90"), ("segmentation", "pixel_acc"),
            ("segmentation", "mean_acc"), ("segmentation", "miou"), ("segmentation", "fwiou"),
            ("segmentation", "iou_static"), ("segmentation", "iou_moving"), ("segmentation_calibrated", "miou"),
            ("segmentation_calibrated", "iou_moving"), ("segmentation_calibrated", "threshold")]
    if result.get("protocol", {}).get("segmentation_depth") == "metric":   # a stereo run: has it learned metres?
        rows[1:1] = [("depth", "abs_rel_unscaled"), ("depth", "scale_ratio")]
    stages = list(result["stages"])
    shown = [s for s in stages if s.startswith("2_") or s.startswith("3b_")]
    header = f"{'task':<24}{'metric':<18}{'EPC++':>9}{'baseline':>10}" + "".join(f"{s[:14]:>16}" for s in shown)
    print("\nHeld-out synthetic evaluation (baselines: train-median depth, zero flow, identity pose, all static)")
    print(header)
    print("-" * len(header))
    for task, metric in rows:
        cells = "".join(f"{_cell(result['stages'][s], task, metric):>16.4f}" for s in shown)
        print(f"{task:<24}{metric:<18}{_cell(result, task, metric):>9.4f}"
              f"{_cell(result['baselines'], task, metric):>10.4f}{cells}")


def _cell(result, task, metric):
    # NaN where an evaluation lacks a metric (an older checkpoint's; the baselines have no rigid flow and no
    # calibrated mask; a curve point inside a stage is not calibrated).
    return result.get(task, {}).get(metric, math.nan)
