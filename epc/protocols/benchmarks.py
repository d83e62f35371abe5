"""The benchmark protocols of ``python -m epc.eval``. Each ``score_TASK(gt, pred=None, nets=None, *,
options)`` reads the ground truth under ``gt`` and scores either the prediction files under ``pred``
or the networks of a trained run (``nets``, an epc.runs.Networks, run on the benchmark's frames that
``gt`` also holds); give one of the two. The options are keyword-only, their defaults the standard
protocol's. Each returns a result dict: "task", "benchmark", "metrics", "counts" (frames, pixels)
and "protocol" (the variant that ran); print_result prints it as tables, write_result as JSON.
docs/evaluation.md describes the protocols.

    score_depth("gt_depths.npz", "pred.npy", pred_kind="disparity", resize="disparity")
    score_flow("kitti/training", nets=networks, benchmark="kitti2015")
    score_synthetic("runs/default")
"""
import glob
import json
import math
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from .. import metrics as ev
from ..atomic import atomic_write
from ..data import io
from ..runs import Networks, build_datasets, build_validation_set, load_run
from . import checkpoint as ckpt
from .files import (EvalInputError, depth_file_pairs, files_under, find_file, kitti_flow_files, load_npy,
                    predicted_flow_path, read_flow, read_poses, require)
from .synthetic import baselines, evaluate_networks, protocol as synthetic_protocol


KITTI_DEPTH_GT_CACHE = "~/.cache/epc/kitti_depth_gt"   # the Velodyne GT maps, projected once per frame


NOT_AVAILABLE = ("not available yet for this task: running a checkpoint on it (available for depth, flow "
                 "kitti2015/kitti2012/sintel, odometry, segmentation, sceneflow, make3d, synthetic); write "
                 "predictions to files and pass --pred")

FLOW_BENCHMARKS = ("kitti2015", "kitti2012", "sintel", "middlebury")


def _one_source(task: str, pred: str | None, nets: Networks | None) -> None:
    """Each protocol scores prediction files or a run's networks, never both at once."""
    if (pred is None) == (nets is None):
        raise ValueError(f"score_{task}: give pred (prediction files) or nets (a run's networks), "
                         + ("not both" if nets is not None else "one of them"))


def score_depth(gt: str, pred: str | None = None, nets: Networks | None = None, *, pred_kind: str = "depth",
                resize: str = "depth", cap: float = ev.MAX_DEPTH, garg_crop: bool = True,
                median_scaling: bool = True, split_file: str | None = None, gt_cache: str | None = None
                ) -> dict[str, Any]:
    """KITTI Eigen depth, per image then the mean (SfMLearner / monodepth2 protocol).

    gt: a folder of GT maps (.png uint16 = metres * 256, or .npy metres), or a stack (gt_depths.npz,
        .npy); with nets the KITTI raw root, GT from the Velodyne scans of the split's frames.
    pred: a folder of .npy maps named like the GT, or one .npy / .npz stack in the GT order.
    pred_kind: "depth", or "disparity" (depth = 1 / value); the networks' output is depth.
    resize: which is resized bilinearly to the GT size, "depth" (SfMLearner) or "disparity" (monodepth2).
    cap: the largest GT depth counted, and the clamp of the prediction, in metres.
    garg_crop: score the Garg crop only (False: the whole image).
    median_scaling: scale each prediction by median(gt) / median(pred) (False: metric depth, e.g. stereo).
    split_file: with nets, the KITTI raw frame list (default the shipped Eigen test list).
    gt_cache: with nets, a folder caching the GT maps made from the scans (None: no cache)."""
    _one_source("depth", pred, nets)
    if nets is not None:
        pred_kind = "depth"
        pairs = ckpt.depth_pairs(gt, nets, split_file=split_file, gt_cache=gt_cache)
    else:
        pairs = depth_file_pairs(gt, pred)
    acc = ev.MeanAccumulator()
    for _, g, p in pairs:
        if pred_kind == "disparity":
            p = 1.0 / np.maximum(p, 1e-12)
        acc.add(ev.eval_depth_kitti(g, p, median_scaling=median_scaling, cap=cap, garg_crop=garg_crop,
                                    resize=resize))
    r = acc.result()
    counts = {"images": r.pop("n_images"), "pixels": r.pop("n_pixels")}
    return {"task": "depth", "benchmark": "kitti_eigen", "metrics": r, "counts": counts,
            "protocol": {"aggregation": "per image, then mean over images",
                         "resize": f"bilinear resize of the {resize} to the GT size",
                         "cap": cap, "min_depth": ev.MIN_DEPTH, "garg_crop": garg_crop,
                         "median_scaling": median_scaling, "pred_kind": pred_kind}}


FlowPredictor = Callable[[str, tuple[int, int]], np.ndarray]


def _kitti_flow_frame(occ_dir: str, noc_dir: str, name: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(GT flow, pixel masks) of one KITTI frame: all / noc / occ with flow_occ, noc alone without it."""
    noc = io.read_kitti_flow_png(os.path.join(noc_dir, name)) if os.path.isdir(noc_dir) else None
    occ = io.read_kitti_flow_png(os.path.join(occ_dir, name)) if os.path.isdir(occ_dir) else None
    if occ is None:
        return noc[0], {"noc": noc[1]}
    return occ[0], ev.kitti_flow_masks(occ[1], noc[1] if noc is not None else None)


def _score_flow_kitti(gt: str, predict: FlowPredictor, benchmark: str, fl_mode: str | None) -> dict[str, Any]:
    occ_dir, noc_dir, names = kitti_flow_files(gt)
    acc = ev.kitti_flow_accumulator(benchmark, fl_mode)
    obj_dir = os.path.join(gt, "obj_map")
    have_obj = os.path.isdir(obj_dir) and benchmark == "kitti2015"
    for name in names:
        gt_flow, masks = _kitti_flow_frame(occ_dir, noc_dir, name)
        pred = predict(os.path.splitext(name)[0], gt_flow.shape[:2])
        obj = io.read_png_mask(os.path.join(obj_dir, name)) if have_obj else None
        acc.add(pred, gt_flow, masks, obj)
    r = acc.result()
    counts = {k: r.pop(k) for k in list(r) if k.startswith("n_")}
    splits = [s for s in ("noc", "occ", "all") if f"epe_{s}" in r]
    proto = acc.protocol()
    proto.update(splits=", ".join(splits), bg_fg="obj_map (0 = background)" if have_obj else "no obj_map: not split",
                 upsampling="bilinear to the GT size, u *= W / w, v *= H / h",
                 gt="all = flow_occ valid, noc = flow_noc valid, occ = all and not noc")
    return {"task": "flow", "benchmark": benchmark, "metrics": r, "counts": counts, "protocol": proto}


def _score_flow_flo(gt: str, predict: FlowPredictor, benchmark: str, sintel_exclude_invalid: bool
                    ) -> dict[str, Any]:
    """Sintel (flow/**/*.flo + occlusions/) and Middlebury (**/*.flo, unknown > 1e9)."""
    sintel = benchmark == "sintel"
    root = os.path.join(gt, "flow") if sintel else gt
    rels = files_under(require(root, "folder"), "*.flo")
    if not rels:
        raise EvalInputError(f"{root}: no .flo file found")
    acc = ev.FlowAccumulator(fl_mode="pooled", epe_mode="pooled")
    for rel in rels:
        gt_flow = io.read_flo(os.path.join(root, rel))
        stem = os.path.splitext(rel)[0]
        pred = predict(stem, gt_flow.shape[:2])
        if sintel:
            occ = io.read_png_mask(find_file(os.path.join(gt, "occlusions"), stem, (".png",), "occlusion mask"))
            inv = None
            if sintel_exclude_invalid:
                inv = io.read_png_mask(find_file(os.path.join(gt, "invalid"), stem, (".png",), "invalid mask"))
            masks = ev.sintel_flow_masks(occ, inv)
        else:
            masks = {"all": ~io.flo_unknown_mask(gt_flow)}
        unknown = io.flo_unknown_mask(gt_flow)
        acc.add(pred, np.where(unknown[..., None], 0.0, gt_flow), masks)  # unknown pixels are masked out
    r = acc.result()
    counts = {k: r.pop(k) for k in list(r) if k.startswith("n_")}
    metrics = {k: v for k, v in r.items() if k.startswith("epe_")}
    proto = {"epe": "pooled: mean over every counted pixel of every frame",
             "pixels": ("all = every pixel" + (" except invalid/" if sintel and sintel_exclude_invalid else "")
                        + ", noc = not occluded, occ = occluded (occlusions/)") if sintel
             else "known pixels (|u|, |v| <= 1e9)"}
    return {"task": "flow", "benchmark": benchmark, "metrics": metrics, "counts": counts, "protocol": proto}


def _flow_files(pred: str, kitti: bool) -> FlowPredictor:
    """stem, GT size -> the predicted flow file of stem (KITTI: also under pred/flow/)."""
    require(pred, "folder")
    if kitti:
        return lambda stem, size: read_flow(predicted_flow_path(pred, stem))
    return lambda stem, size: read_flow(find_file(pred, stem, (".flo", ".npy", ".png"), "prediction"))


def score_flow(gt: str, pred: str | None = None, nets: Networks | None = None, *, benchmark: str = "kitti2015",
               fl_mode: str | None = None, sintel_exclude_invalid: bool = False, sintel_pass: str = "final"
               ) -> dict[str, Any]:
    """Optical flow: KITTI 2012/2015 (noc / occ / all, Fl pooled and per image), Sintel, Middlebury.

    gt: KITTI: the folder of flow_occ/, flow_noc/, obj_map/ (and image_2/ for nets); Sintel: training/
        (flow/**/*.flo, occlusions/, invalid/; final/ or clean/ for nets); Middlebury: **/*.flo.
    pred: a folder of flows named like the GT files (KITTI PNG, .flo or .npy), upsampled with vector
        scaling where smaller.
    benchmark: "kitti2015", "kitti2012", "sintel" or "middlebury" (prediction files only).
    fl_mode: KITTI, which Fl is reported as fl_*, "pooled" or "per_image" (None: pooled for kitti2015,
        per image for kitti2012; both are in the metrics).
    sintel_exclude_invalid: Sintel, leave out the pixels of invalid/ (False: every pixel counts).
    sintel_pass: Sintel with nets, the rendering pass whose frames are fed, "final" or "clean"."""
    _one_source("flow", pred, nets)
    if benchmark not in FLOW_BENCHMARKS:
        raise ValueError(f"score_flow: benchmark {benchmark!r}, expected one of {', '.join(FLOW_BENCHMARKS)}")
    kitti = benchmark in ("kitti2015", "kitti2012")
    if nets is not None and benchmark == "middlebury":
        raise EvalInputError(NOT_AVAILABLE)
    if kitti:
        kitti_flow_files(gt)  # the GT layout is checked before the predictions are
    else:
        require(gt, "folder")
    if nets is not None:
        predict = ckpt.flow_predictor(gt, nets, benchmark=benchmark, sintel_pass=sintel_pass)
    else:
        predict = _flow_files(pred, kitti)
    if kitti:
        return _score_flow_kitti(gt, predict, benchmark, fl_mode)
    return _score_flow_flo(gt, predict, benchmark, sintel_exclude_invalid)


def _pose_sequences(gt: str, pred: str | None) -> tuple[str, list[str]]:
    """(folder searched, sequences NN): those of pred/NN.txt, or of gt/poses/NN.txt with gt/sequences/NN/."""
    if pred is None:
        where = os.path.join(gt, "poses")
        return where, sorted(os.path.splitext(os.path.basename(p))[0]
                             for p in glob.glob(os.path.join(where, "[0-9][0-9].txt"))
                             if os.path.isdir(os.path.join(gt, "sequences", os.path.basename(p)[:2])))
    where = require(pred, "folder")
    return where, sorted(os.path.splitext(os.path.basename(p))[0]
                         for p in glob.glob(os.path.join(pred, "[0-9][0-9].txt")))


def _odometry_protocol(align: str) -> dict[str, str]:
    return {"t_err_r_err": "KITTI devkit segments 100..800 m every 10 frames; t_err in %, r_err in deg / 100 m "
                           "(kitti-odom-eval: both trajectories re-expressed in the first estimated frame first)",
            "alignment": align, "ate_rmse": "kitti-odom-eval ATE: RMSE of positions after the alignment",
            "rpe": "mean over consecutive frames (m, deg)",
            "ate_mean_std": "SfMLearner 5-frame snippet ATE over every 5 consecutive frames of the pose file "
                            "(no alignment option applies)"}


def score_odometry(gt: str, pred: str | None = None, nets: Networks | None = None, *, align: str = "none",
                   seqs: Sequence[str] | None = None) -> dict[str, Any]:
    """KITTI odometry: t_err / r_err (devkit segments), ATE / RPE (kitti-odom-eval), 5-frame snippet ATE.

    gt: the folder of GT pose files NN.txt (12 floats a line); with nets the KITTI odometry root
        (sequences/NN/image_2/, poses/NN.txt).
    pred: the folder of estimated pose files NN.txt (12 floats, or frame index + 12 floats, a line).
    align: the kitti-odom-eval alignment before the metrics, "none" (KITTI devkit) or one of
        epc.metrics.ALIGNMENTS.
    seqs: the sequences scored, e.g. ("09", "10") (None: every NN.txt of pred, or of gt/poses/)."""
    _one_source("odometry", pred, nets)
    require(gt, "folder")
    where, found = _pose_sequences(gt, pred)
    seqs = list(seqs or found)
    if not seqs:
        raise EvalInputError(f"{where}: no NN.txt pose file found")
    per_seq, frames = {}, 0
    for s in seqs:
        if nets is not None:
            gt_poses, ids, est = ckpt.trajectory(gt, nets, s)
        else:
            _, gt_poses = read_poses(os.path.join(gt, f"{s}.txt"))
            ids, est = read_poses(os.path.join(pred, f"{s}.txt"))
        if ids is None and len(est) != len(gt_poses):
            raise EvalInputError(f"{pred}/{s}.txt: {len(est)} poses for {len(gt_poses)} GT frames "
                                 "(use 'index + 12 floats' lines for a subset)")
        r = ev.odometry_toolbox_eval(gt_poses, est, ids, None if align == "none" else align)
        r.update(ev.ate_5frame_sequence(gt_poses if ids is None else gt_poses[ids], est))
        per_seq[s] = r
        frames += len(est)
    keys = ("t_err", "r_err", "ate_rmse", "rpe_trans", "rpe_rot", "ate_mean", "ate_std")
    mean = {f"mean_{k}": float(np.mean([per_seq[s][k] for s in seqs])) for k in keys}
    counts = {"sequences": float(len(seqs)), "frames": float(frames),
              "segments": float(sum(per_seq[s]["n_segments"] for s in seqs)),
              "snippets": float(sum(per_seq[s]["n_snippets"] for s in seqs))}
    return {"task": "odometry", "benchmark": "kitti_odometry", "metrics": mean, "per_sequence": per_seq,
            "counts": counts, "protocol": _odometry_protocol(align)}


def _moving_protocol(moving_threshold: float, scales: Sequence[float | None]) -> dict[str, Any]:
    """How a run's moving masks were made, and where disp_occ_0 gave the depth scale."""
    known = [k for k in scales if k is not None]
    proto = {"moving": f"HMP ||M_d|| > {moving_threshold:g} (alpha_s = 0), frame t against t+1, nearest-"
                       "neighbour resize of the mask to the GT size",
             "moving_threshold": moving_threshold,
             "depth_scale": (f"per image: median of disp_occ_0 depth (f * {ev.KITTI_BASELINE} m / d) over the "
                             f"network's ({len(known)} of {len(scales)} images)" if known else "")}
    if len(known) < len(scales):
        proto["depth_scale"] += ("; " if known else "") + (
            f"{len(scales) - len(known)} image(s) without disp_occ_0: network units (scale 1), so the "
            "threshold is in the network's depth units there")
    return proto


def score_segmentation(gt: str, pred: str | None = None, nets: Networks | None = None, *, threshold: float = 0.5,
                       moving_threshold: float = ev.KITTI_MOVING_THRESHOLD) -> dict[str, Any]:
    """Moving-object segmentation on KITTI 2015 obj_map: 2 classes, confusion matrix pooled over images.

    gt: a folder holding obj_map/*.png (or the PNGs themselves); with nets the KITTI 2015 training
        folder (also image_2/, calib_cam_to_cam/; disp_occ_0/ gives the depth scale).
    pred: a folder of masks named like the GT: PNG (> 0 = moving) or .npy (> threshold).
    threshold: the threshold of .npy mask probabilities.
    moving_threshold: with nets, the HMP's ||M_d|| above which a pixel is moving (metres where
        disp_occ_0 gives the scale; the paper's 3 by default)."""
    _one_source("segmentation", pred, nets)
    require(gt, "folder")
    if nets is not None:
        predict, scales = ckpt.moving_predictor(gt, nets, moving_threshold=moving_threshold), []
    else:
        require(pred, "folder")
    root = os.path.join(gt, "obj_map") if os.path.isdir(os.path.join(gt, "obj_map")) else gt
    names = sorted(os.path.basename(f) for f in glob.glob(os.path.join(root, "*.png")))
    if not names:
        raise EvalInputError(f"{root}: no obj_map PNG found")
    cm = ev.ConfusionMatrix(2)
    for name in names:
        gt_mask = io.read_png_mask(os.path.join(root, name))
        stem = os.path.splitext(name)[0]
        if nets is not None:
            mask, scale = predict(stem, gt_mask.shape[:2])
            scales.append(scale)
        else:
            p = find_file(pred, stem, (".png", ".npy"), "predicted mask")
            mask = io.read_png_mask(p) if p.endswith(".png") else load_npy(p) > threshold
        cm.add(gt_mask, np.asarray(mask).squeeze() > 0)
    r = cm.scores()
    counts = {"images": float(len(names)), "pixels": r.pop("n")}
    proto = {"classes": "2 (obj_map > 0 = moving)", "aggregation": "confusion matrix pooled over images",
             "confusion_matrix": cm.matrix.tolist()}
    if nets is not None:
        proto.update(_moving_protocol(moving_threshold, scales))
        counts["images_gt_scaled"] = float(sum(k is not None for k in scales))
    return {"task": "segmentation", "benchmark": "kitti2015_obj_map", "metrics": r, "counts": counts,
            "protocol": proto}


def _submitted_disparity(path: str) -> np.ndarray:
    d, v = io.read_kitti_disparity_png(path)
    d = d.astype(np.float64)
    d[~v] = -1.0  # as the MATLAB devkit's disp_read.m
    return d


def score_sceneflow(gt: str, pred: str | None = None, nets: Networks | None = None) -> dict[str, Any]:
    """KITTI 2015 scene flow D1 / D2 / FL / SF, pooled, background / foreground / all.

    gt: the folder of disp_occ_0/, disp_occ_1/, flow_occ/ (obj_map/ optional); with nets the KITTI 2015
        training folder (also image_2/, calib_cam_to_cam/).
    pred: a folder in the KITTI submission layout: disp_0/, disp_1/, flow/ (PNGs)."""
    _one_source("sceneflow", pred, nets)
    require(gt, "folder")
    if nets is not None:
        predict = ckpt.sceneflow_predictor(gt, nets)
    else:
        require(pred, "folder")
    names = sorted(os.path.basename(f) for f in glob.glob(os.path.join(gt, "disp_occ_0", "*.png")))
    if not names:
        raise EvalInputError(f"{gt}: expected the KITTI 2015 layout disp_occ_0/, disp_occ_1/, flow_occ/ "
                             "(obj_map/ optional)")
    acc = ev.SceneFlowAccumulator()
    obj_dir = os.path.join(gt, "obj_map")
    for name in names:
        g0 = io.read_kitti_disparity_png(os.path.join(gt, "disp_occ_0", name))[0]
        g1 = io.read_kitti_disparity_png(os.path.join(gt, "disp_occ_1", name))[0]
        fg, fv = io.read_kitti_flow_png(os.path.join(gt, "flow_occ", name))
        if nets is not None:
            p0, p1, pf = predict(os.path.splitext(name)[0], g0)
        else:
            p0 = _submitted_disparity(require(os.path.join(pred, "disp_0", name)))
            p1 = _submitted_disparity(require(os.path.join(pred, "disp_1", name)))
            pf = io.read_kitti_flow_png(require(os.path.join(pred, "flow", name)))[0]
        obj = io.read_png_mask(os.path.join(obj_dir, name)) if os.path.isdir(obj_dir) else None
        acc.add(g0, g1, fg, fv, p0, p1, pf, obj)
    r = acc.result()
    counts = {k: r.pop(k) for k in list(r) if k.startswith("n_")}
    return {"task": "sceneflow", "benchmark": "kitti2015", "metrics": r, "counts": counts,
            "protocol": {"aggregation": "pooled (outliers summed / valid pixels summed over images, devkit)",
                         "outlier": "> 3 px and > 5 % of the GT (disparity or flow magnitude)",
                         "sf": "any of D1, D2, FL on pixels valid in all three GT maps",
                         "invalid_estimates": "disparity -1 (MATLAB devkit disp_read.m; no interpolation)",
                         "bg_fg": "obj_map (0 = background)" if os.path.isdir(obj_dir) else "no obj_map",
                         **({"mono_disparities": ckpt.MONO_SCENEFLOW} if nets is not None else {})}}


def _make3d_file_pairs(gt: str, pred: str) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """(name, GT grid, prediction) of the .npy files; the folders are checked at the call."""
    require(pred, "folder")
    rels = files_under(gt, "*.npy")
    if not rels:
        raise EvalInputError(f"{gt}: no .npy GT grid found (55 x 305 depth, metres)")
    return ((rel, load_npy(os.path.join(gt, rel)),
             np.squeeze(load_npy(find_file(pred, os.path.splitext(rel)[0], (".npy",), "prediction"))))
            for rel in rels)


def score_make3d(gt: str, pred: str | None = None, nets: Networks | None = None, *,
                 pred_full_image: bool = False) -> dict[str, Any]:
    """Make3D C1: per image, median scaling, 0 < gt < 70 m, then the mean.

    gt: a folder of .npy GT grids (55, 305) in metres (Position3DGrid[..., 3] of the .mat files); with
        nets the Make3D root (Test134/img-*.jpg, Gridlaserdata/depth_sph_corr-*.mat; needs scipy).
    pred: a folder of .npy depth predictions named like the GT.
    pred_full_image: the predictions cover the full image (False: the 2:1 centre crop, which is what
        the networks see)."""
    _one_source("make3d", pred, nets)
    require(gt, "folder")
    if nets is not None:
        pred_full_image = False
        pairs = ckpt.make3d_pairs(gt, nets)
    else:
        pairs = _make3d_file_pairs(gt, pred)
    acc = ev.MeanAccumulator()
    for rel, g, p in pairs:
        try:
            acc.add(ev.eval_depth_make3d(g, p, pred_is_cropped=not pred_full_image))
        except ValueError as e:
            raise EvalInputError(f"{os.path.join(gt, rel)}: {e}") from None
    r = acc.result()
    counts = {"images": r.pop("n_images"), "pixels": r.pop("n_pixels")}
    return {"task": "make3d", "benchmark": "make3d_c1", "metrics": r, "counts": counts,
            "protocol": {"mask": "0 < gt < 70 m", "crop": "2:1 centre crop; grid rows 17..38" + (
                             " (the crop of the image is the network input)" if nets is not None else ""),
                         "scaling": "per-image median", "resize": "bilinear, prediction to the grid",
                         "aggregation": "per image, then mean"}}


def score_synthetic(checkpoint: str, *, truth: Sequence[str] = (), error_scale: float = 1.0) -> dict[str, Any]:
    """A trained run on the held-out synthetic worlds of its configuration (epc.protocols.synthetic).

    checkpoint: the epc.train run directory (or its checkpoint.pt) of a run on synthetic data.
    truth: segmentation only, the HMP inputs taken from the ground truth instead of the networks,
        some of epc.protocols.synthetic.SEGMENTATION_INPUTS (which input limits the moving mask).
    error_scale: segmentation only, the other HMP inputs moved toward the ground truth, their errors
        error_scale times the networks' (0: the truth, 1: the networks)."""
    config, nets = load_run(checkpoint)
    if config.data.source != "synthetic":
        raise EvalInputError(f"synthetic: {checkpoint} was trained on {config.data.source!r} data")
    train_set, test_set = build_datasets(config)
    result = evaluate_networks(Networks(nets, (config.data.height, config.data.width)), test_set,
                               config.data.batch_size, truth=truth, error_scale=error_scale,
                               metric_depth=config.data.stereo, validation=build_validation_set(config),
                               statistic=config.segmentation_statistic)
    # eval.json's layout (epc.training): the tasks' metrics, "baselines" and "protocol" at the top.
    return {"task": "synthetic", "benchmark": "held-out synthetic worlds", **result,
            "baselines": baselines(train_set, test_set),
            "counts": {"snippets": float(len(test_set)), "sequences": float(len(test_set.sequences))},
            "protocol": {**synthetic_protocol(config.data.stereo, config.segmentation_statistic),
                         "segmentation_truth": list(truth),
                         "segmentation_error_scale": error_scale}}


def _fmt(v: Any, counts: bool = False) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return f"{v:.0f}" if counts and v.is_integer() else f"{v:.5f}"
    return str(v)


def print_table(title: str, rows: Sequence[tuple[str, Any]], counts: bool = False) -> None:
    """rows: list of (name, value); prints an aligned two-column table (counts: integers as such)."""
    print(title)
    width = max((len(k) for k, _ in rows), default=0)
    for k, v in rows:
        print(f"  {k:<{width}}  {_fmt(v, counts or k.startswith('n_'))}")


def print_result(result: dict[str, Any]) -> None:
    """Prints a result's metrics (and per-sequence blocks), its protocol and what was counted."""
    print_table(f"{result['task']} ({result.get('benchmark', '')})".replace(" ()", ""),
                sorted(_metric_rows(result).items()))
    for name, m in result.get("per_sequence", {}).items():
        print_table(f"sequence {name}", sorted(m.items()), counts=False)
    print_table("protocol", sorted((k, str(v)) for k, v in result["protocol"].items()))
    print_table("counted", sorted(result["counts"].items()), counts=True)


def _metric_rows(result: dict[str, Any]) -> dict[str, Any]:
    """A benchmark's "metrics", or those of eval.json's layout (synthetic: one mapping per task and the
    baselines' tasks) as task.metric and baselines.task.metric."""
    if "metrics" in result:
        return result["metrics"]
    rows = {}
    for task, values in result.items():
        if task in ("counts", "protocol") or not isinstance(values, dict):
            continue
        for name, value in values.items():
            if isinstance(value, dict):
                rows.update({f"{task}.{name}.{k}": v for k, v in value.items()})
            else:
                rows[f"{task}.{name}"] = value
    return rows


def write_result(result: dict[str, Any], path: str) -> str:
    """Writes the result as JSON to path (its folder made where missing); returns path."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    atomic_write(path, json.dumps(result, indent=2, allow_nan=True))
    return path


CHECKPOINT_TASKS = ("depth", "flow", "odometry", "segmentation", "sceneflow", "make3d", "synthetic")


# The protocol of each task: score_synthetic(checkpoint, ...), the others score_TASK(gt, pred, nets, ...).
TASKS = {"depth": score_depth, "flow": score_flow, "odometry": score_odometry, "segmentation": score_segmentation,
         "sceneflow": score_sceneflow, "make3d": score_make3d, "synthetic": score_synthetic}
