"""The benchmark protocols of ``python -m epc.eval``: each ``score_TASK(args, nets)`` reads the ground
truth and either prediction files (args.pred) or the networks of a run (nets, epc.runs.Networks;
args.checkpoint) and returns a result dict: "task", "benchmark", "metrics", "counts" (frames,
pixels) and "protocol" (the variant that ran). ``args`` holds the task's options (epc.eval's
command line documents each); docs/evaluation.md describes the protocols."""
import argparse
import glob
import os
from typing import Any

import numpy as np

from .. import metrics as ev
from ..data import io
from ..runs import Networks, build_datasets, build_validation_set, load_run
from . import checkpoint as ckpt
from .files import (EvalInputError, depth_file_pairs, files_under, find_file, kitti_flow_files, load_npy,
                    predicted_flow_path, read_flow, read_poses, require)
from .synthetic import baselines, evaluate_networks, protocol as synthetic_protocol


NOT_AVAILABLE = ("not available yet for this task: running a checkpoint on it (available for depth, flow "
                 "kitti2015/kitti2012/sintel, odometry, segmentation, sceneflow, make3d, synthetic); write "
                 "predictions to files and pass --pred")


def kitti_raw_root(args: argparse.Namespace) -> str | None:
    """depth: the GT of prediction files (--gt), or the KITTI raw root of --checkpoint (--data-root,
    or --gt as before)."""
    if args.data_root and not args.checkpoint:
        raise EvalInputError("--data-root: the KITTI raw root goes with --checkpoint RUN; prediction files "
                             "are scored with --gt GT --pred PRED")
    if args.data_root and args.gt:
        raise EvalInputError("give --data-root or --gt, not both (with --checkpoint both name the KITTI raw root)")
    if not (args.data_root or args.gt):
        raise EvalInputError("--gt GT is required (with --checkpoint: --data-root KITTI_RAW_ROOT)")
    return args.data_root or args.gt


def score_depth(args: argparse.Namespace, nets: Networks | None = None) -> dict[str, Any]:
    acc = ev.MeanAccumulator()
    if args.checkpoint:
        args.pred_kind = "depth"
    pairs = ckpt.depth_pairs(args, nets) if args.checkpoint else depth_file_pairs(args.gt, args.pred)
    for _, g, p in pairs:
        if args.pred_kind == "disparity":
            p = 1.0 / np.maximum(p, 1e-12)
        acc.add(ev.eval_depth_kitti(g, p, median_scaling=not args.no_median_scaling, cap=args.cap,
                                    garg_crop=not args.no_garg_crop, resize=args.resize))
    r = acc.result()
    counts = {"images": r.pop("n_images"), "pixels": r.pop("n_pixels")}
    return {"task": "depth", "benchmark": "kitti_eigen", "metrics": r, "counts": counts,
            "protocol": {"aggregation": "per image, then mean over images",
                         "resize": f"bilinear resize of the {args.resize} to the GT size",
                         "cap": args.cap, "min_depth": ev.MIN_DEPTH, "garg_crop": not args.no_garg_crop,
                         "median_scaling": not args.no_median_scaling, "pred_kind": args.pred_kind}}


def score_flow_kitti(args: argparse.Namespace, nets: Networks | None = None) -> dict[str, Any]:
    occ_dir, noc_dir, names = kitti_flow_files(args.gt)
    acc = ev.kitti_flow_accumulator(args.benchmark, args.fl_mode)
    have_occ, have_noc = os.path.isdir(occ_dir), os.path.isdir(noc_dir)
    obj_dir = os.path.join(args.gt, "obj_map")
    have_obj = os.path.isdir(obj_dir) and args.benchmark == "kitti2015"
    if args.checkpoint:
        predict = ckpt.flow_predictor(args, nets)
    else:
        require(args.pred, "folder")
        predict = lambda stem, size: read_flow(predicted_flow_path(args.pred, stem))  # noqa: E731
    for name in names:
        stem = os.path.splitext(name)[0]
        noc = io.read_kitti_flow_png(os.path.join(noc_dir, name)) if have_noc else None
        occ = io.read_kitti_flow_png(os.path.join(occ_dir, name)) if have_occ else None
        gt_flow = occ[0] if occ is not None else noc[0]
        pred = predict(stem, gt_flow.shape[:2])
        if occ is not None:
            masks = ev.kitti_flow_masks(occ[1], noc[1] if noc is not None else None)
        else:
            masks = {"noc": noc[1]}
        obj = io.read_png_mask(os.path.join(obj_dir, name)) if have_obj else None
        acc.add(pred, gt_flow, masks, obj)
    r = acc.result()
    counts = {k: r.pop(k) for k in list(r) if k.startswith("n_")}
    splits = [s for s in ("noc", "occ", "all") if f"epe_{s}" in r]
    proto = acc.protocol()
    proto.update(splits=", ".join(splits), bg_fg="obj_map (0 = background)" if have_obj else "no obj_map: not split",
                 upsampling="bilinear to the GT size, u *= W / w, v *= H / h",
                 gt="all = flow_occ valid, noc = flow_noc valid, occ = all and not noc")
    return {"task": "flow", "benchmark": args.benchmark, "metrics": r, "counts": counts, "protocol": proto}


def score_flow_flo(args: argparse.Namespace, nets: Networks | None = None) -> dict[str, Any]:
    """Sintel (flow/**/*.flo + occlusions/) and Middlebury (**/*.flo, unknown > 1e9)."""
    require(args.gt, "folder")
    if args.checkpoint:
        predict = ckpt.flow_predictor(args, nets)
    else:
        require(args.pred, "folder")
        predict = lambda stem, size: read_flow(  # noqa: E731
            find_file(args.pred, stem, (".flo", ".npy", ".png"), "prediction"))
    sintel = args.benchmark == "sintel"
    root = os.path.join(args.gt, "flow") if sintel else args.gt
    rels = files_under(require(root, "folder"), "*.flo")
    if not rels:
        raise EvalInputError(f"{root}: no .flo file found")
    acc = ev.FlowAccumulator(fl_mode="pooled", epe_mode="pooled")
    for rel in rels:
        gt = io.read_flo(os.path.join(root, rel))
        stem = os.path.splitext(rel)[0]
        pred = predict(stem, gt.shape[:2])
        if sintel:
            occ = io.read_png_mask(find_file(os.path.join(args.gt, "occlusions"), stem, (".png",), "occlusion mask"))
            inv = None
            if args.sintel_exclude_invalid:
                inv = io.read_png_mask(find_file(os.path.join(args.gt, "invalid"), stem, (".png",), "invalid mask"))
            masks = ev.sintel_flow_masks(occ, inv)
        else:
            masks = {"all": ~io.flo_unknown_mask(gt)}
        unknown = io.flo_unknown_mask(gt)
        acc.add(pred, np.where(unknown[..., None], 0.0, gt), masks)  # unknown pixels are masked out
    r = acc.result()
    counts = {k: r.pop(k) for k in list(r) if k.startswith("n_")}
    metrics = {k: v for k, v in r.items() if k.startswith("epe_")}
    proto = {"epe": "pooled: mean over every counted pixel of every frame",
             "pixels": ("all = every pixel" + (" except invalid/" if sintel and args.sintel_exclude_invalid else "")
                        + ", noc = not occluded, occ = occluded (occlusions/)") if sintel
             else "known pixels (|u|, |v| <= 1e9)"}
    return {"task": "flow", "benchmark": args.benchmark, "metrics": metrics, "counts": counts, "protocol": proto}


def score_flow(args: argparse.Namespace, nets: Networks | None = None) -> dict[str, Any]:
    if args.benchmark in ("kitti2015", "kitti2012"):
        return score_flow_kitti(args, nets)
    return score_flow_flo(args, nets)


def score_odometry(args: argparse.Namespace, nets: Networks | None = None) -> dict[str, Any]:
    require(args.gt, "folder")
    if args.checkpoint:
        where = os.path.join(args.gt, "poses")
        seqs = args.seqs or sorted(os.path.splitext(os.path.basename(p))[0]
                                   for p in glob.glob(os.path.join(where, "[0-9][0-9].txt"))
                                   if os.path.isdir(os.path.join(args.gt, "sequences", os.path.basename(p)[:2])))
    else:
        where = require(args.pred, "folder")
        seqs = args.seqs or sorted(os.path.splitext(os.path.basename(p))[0]
                                   for p in glob.glob(os.path.join(args.pred, "[0-9][0-9].txt")))
    if not seqs:
        raise EvalInputError(f"{where}: no NN.txt pose file found")
    align = None if args.align == "none" else args.align
    per_seq, frames = {}, 0
    for s in seqs:
        if args.checkpoint:
            gt, ids, est = ckpt.trajectory(args, nets, s)
        else:
            _, gt = read_poses(os.path.join(args.gt, f"{s}.txt"))
            ids, est = read_poses(os.path.join(args.pred, f"{s}.txt"))
        if ids is None and len(est) != len(gt):
            raise EvalInputError(f"{args.pred}/{s}.txt: {len(est)} poses for {len(gt)} GT frames "
                                 "(use 'index + 12 floats' lines for a subset)")
        r = ev.odometry_toolbox_eval(gt, est, ids, align)
        sub = gt if ids is None else gt[ids]
        r.update(ev.ate_5frame_sequence(sub, est))
        per_seq[s] = r
        frames += len(est)
    keys = ("t_err", "r_err", "ate_rmse", "rpe_trans", "rpe_rot", "ate_mean", "ate_std")
    mean = {f"mean_{k}": float(np.mean([per_seq[s][k] for s in seqs])) for k in keys}
    counts = {"sequences": float(len(seqs)), "frames": float(frames),
              "segments": float(sum(per_seq[s]["n_segments"] for s in seqs)),
              "snippets": float(sum(per_seq[s]["n_snippets"] for s in seqs))}
    return {"task": "odometry", "benchmark": "kitti_odometry", "metrics": mean, "per_sequence": per_seq,
            "counts": counts,
            "protocol": {"t_err_r_err": "KITTI devkit segments 100..800 m every 10 frames; t_err in %, r_err in "
                                        "deg / 100 m (kitti-odom-eval: both trajectories re-expressed in the "
                                        "first estimated frame first)",
                         "alignment": args.align, "ate_rmse": "kitti-odom-eval ATE: RMSE of positions after "
                         "the alignment", "rpe": "mean over consecutive frames (m, deg)",
                         "ate_mean_std": "SfMLearner 5-frame snippet ATE over every 5 consecutive frames of "
                                         "the pose file (no alignment option applies)"}}


def score_segmentation(args: argparse.Namespace, nets: Networks | None = None) -> dict[str, Any]:
    require(args.gt, "folder")
    if args.checkpoint:
        predict, scales = ckpt.moving_predictor(args, nets), []
    else:
        require(args.pred, "folder")
    root = os.path.join(args.gt, "obj_map") if os.path.isdir(os.path.join(args.gt, "obj_map")) else args.gt
    names = sorted(os.path.basename(f) for f in glob.glob(os.path.join(root, "*.png")))
    if not names:
        raise EvalInputError(f"{root}: no obj_map PNG found")
    cm = ev.ConfusionMatrix(2)
    for name in names:
        gt = io.read_png_mask(os.path.join(root, name))
        stem = os.path.splitext(name)[0]
        if args.checkpoint:
            pred, scale = predict(stem, gt.shape[:2])
            scales.append(scale)
        else:
            p = find_file(args.pred, stem, (".png", ".npy"), "predicted mask")
            pred = io.read_png_mask(p) if p.endswith(".png") else load_npy(p) > args.threshold
        cm.add(gt, np.asarray(pred).squeeze() > 0)
    r = cm.scores()
    counts = {"images": float(len(names)), "pixels": r.pop("n")}
    proto = {"classes": "2 (obj_map > 0 = moving)", "aggregation": "confusion matrix pooled over images",
             "confusion_matrix": cm.matrix.tolist()}
    if args.checkpoint:
        known = [k for k in scales if k is not None]
        proto["moving"] = (f"HMP ||M_d|| > {args.moving_threshold:g} (alpha_s = 0), frame t against t+1, nearest-"
                           "neighbour resize of the mask to the GT size")
        proto["moving_threshold"] = args.moving_threshold
        proto["depth_scale"] = (f"per image: median of disp_occ_0 depth (f * {ev.KITTI_BASELINE} m / d) over the "
                                f"network's ({len(known)} of {len(scales)} images)" if known else "")
        if len(known) < len(scales):
            proto["depth_scale"] += ("; " if known else "") + (
                f"{len(scales) - len(known)} image(s) without disp_occ_0: network units (scale 1), so the "
                "threshold is in the network's depth units there")
        counts["images_gt_scaled"] = float(len(known))
    return {"task": "segmentation", "benchmark": "kitti2015_obj_map", "metrics": r, "counts": counts,
            "protocol": proto}


def score_sceneflow(args: argparse.Namespace, nets: Networks | None = None) -> dict[str, Any]:
    require(args.gt, "folder")
    if args.checkpoint:
        predict = ckpt.sceneflow_predictor(args, nets)
    else:
        require(args.pred, "folder")
    names = sorted(os.path.basename(f) for f in glob.glob(os.path.join(args.gt, "disp_occ_0", "*.png")))
    if not names:
        raise EvalInputError(f"{args.gt}: expected the KITTI 2015 layout disp_occ_0/, disp_occ_1/, flow_occ/ "
                             "(obj_map/ optional)")
    acc = ev.SceneFlowAccumulator()
    obj_dir = os.path.join(args.gt, "obj_map")

    def est_disp(path):
        d, v = io.read_kitti_disparity_png(path)
        d = d.astype(np.float64)
        d[~v] = -1.0  # as the MATLAB devkit's disp_read.m
        return d

    for name in names:
        g0 = io.read_kitti_disparity_png(os.path.join(args.gt, "disp_occ_0", name))[0]
        g1 = io.read_kitti_disparity_png(os.path.join(args.gt, "disp_occ_1", name))[0]
        fg, fv = io.read_kitti_flow_png(os.path.join(args.gt, "flow_occ", name))
        if args.checkpoint:
            p0, p1, pf = predict(os.path.splitext(name)[0], g0)
        else:
            p0 = est_disp(require(os.path.join(args.pred, "disp_0", name)))
            p1 = est_disp(require(os.path.join(args.pred, "disp_1", name)))
            pf = io.read_kitti_flow_png(require(os.path.join(args.pred, "flow", name)))[0]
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
                         **({"mono_disparities": ckpt.MONO_SCENEFLOW} if args.checkpoint else {})}}


def score_make3d(args: argparse.Namespace, nets: Networks | None = None) -> dict[str, Any]:
    require(args.gt, "folder")
    if args.checkpoint:
        args.pred_full_image = False
        pairs = ckpt.make3d_pairs(args, nets)
    else:
        require(args.pred, "folder")
        rels = files_under(args.gt, "*.npy")
        if not rels:
            raise EvalInputError(f"{args.gt}: no .npy GT grid found (55 x 305 depth, metres)")
        pairs = ((rel, load_npy(os.path.join(args.gt, rel)),
                  np.squeeze(load_npy(find_file(args.pred, os.path.splitext(rel)[0], (".npy",), "prediction"))))
                 for rel in rels)
    acc = ev.MeanAccumulator()
    for rel, g, p in pairs:
        try:
            acc.add(ev.eval_depth_make3d(g, p, pred_is_cropped=not args.pred_full_image))
        except ValueError as e:
            raise EvalInputError(f"{os.path.join(args.gt, rel)}: {e}") from None
    r = acc.result()
    counts = {"images": r.pop("n_images"), "pixels": r.pop("n_pixels")}
    return {"task": "make3d", "benchmark": "make3d_c1", "metrics": r, "counts": counts,
            "protocol": {"mask": "0 < gt < 70 m", "crop": "2:1 centre crop; grid rows 17..38" + (
                             " (the crop of the image is the network input)" if args.checkpoint else ""),
                         "scaling": "per-image median", "resize": "bilinear, prediction to the grid",
                         "aggregation": "per image, then mean"}}


def score_synthetic(args: argparse.Namespace, nets: Networks | None = None) -> dict[str, Any]:
    """A trained run on the held-out synthetic worlds of its configuration (epc.protocols.synthetic)."""
    if not args.checkpoint:
        raise EvalInputError("synthetic: --checkpoint RUN_DIR (an epc.train run directory) is required")
    config, nets = load_run(args.checkpoint)
    if config.data.source != "synthetic":
        raise EvalInputError(f"synthetic: {args.checkpoint} was trained on {config.data.source!r} data")
    train_set, test_set = build_datasets(config)
    result = evaluate_networks(Networks(nets, (config.data.height, config.data.width)), test_set,
                               config.data.batch_size, truth=args.truth, error_scale=args.error_scale,
                               metric_depth=config.data.stereo, validation=build_validation_set(config),
                               statistic=config.segmentation_statistic)
    base = baselines(train_set, test_set)
    metrics = {f"{task}.{k}": v for task, values in result.items() for k, v in values.items()}
    metrics.update({f"baseline.{task}.{k}": v for task, values in base.items() for k, v in values.items()})
    return {"task": "synthetic", "benchmark": "held-out synthetic worlds", "metrics": metrics,
            "counts": {"snippets": float(len(test_set)), "sequences": float(len(test_set.sequences))},
            "protocol": {**synthetic_protocol(config.data.stereo, config.segmentation_statistic),
                         "segmentation_truth": list(args.truth),
                         "segmentation_error_scale": args.error_scale}}


CHECKPOINT_TASKS = ("depth", "flow", "odometry", "segmentation", "sceneflow", "make3d", "synthetic")


TASKS = {"depth": score_depth, "flow": score_flow, "odometry": score_odometry, "segmentation": score_segmentation,
         "sceneflow": score_sceneflow, "make3d": score_make3d, "synthetic": score_synthetic}
