"""Command line of the benchmarks: `python -m epc.eval TASK --gt DIR --pred DIR [--out result.json]`.

Tasks: depth, flow, odometry, segmentation, sceneflow, make3d (folders of predictions in the standard
file formats, scored by epc.evaluate) and synthetic. Each prints a table and, with --out, writes a
JSON holding the metrics, the protocol variant that ran and the numbers of frames / pixels counted.
Run `python -m epc.eval TASK -h` for the layouts each task expects.

`synthetic --checkpoint RUN_DIR` runs a trained epc.train run on the held-out synthetic worlds of
its configuration. Every other task (flow: kitti2015, kitti2012, sintel) takes --checkpoint RUN_DIR
instead of --pred: the networks of the run (eval mode, no gradient) run on
the benchmark's frames at the run's network size (data.height x data.width, or --size HxW) and the
predictions are scored by the same code as --pred (epc.inference); "protocol" says so. For depth,
--gt is the KITTI raw root (frames of --split-file, default the shipped Eigen test list, GT from the
Velodyne scans); for odometry the KITTI odometry root (sequences/, poses/); for flow, segmentation
and sceneflow the benchmark folder (KITTI: training/ with image_2/, calib_cam_to_cam/; Sintel:
training/); for make3d the Make3D root (Test134/img-*.jpg, Gridlaserdata/*.mat; needs scipy; the
network sees the 2:1 centre crop). Not available yet: --checkpoint with flow --benchmark middlebury.
"""
import argparse
import glob
import json
import math
import os
import sys

import numpy as np

from epc import evaluate as ev

NOT_AVAILABLE = ("not available yet for this task: running a checkpoint on it (available for depth, flow "
                 "kitti2015/kitti2012/sintel, odometry, segmentation, sceneflow, make3d, synthetic); write "
                 "predictions to files and pass --pred")


class EvalInputError(ValueError):
    """A problem with the command's inputs (missing file, unknown layout)."""


def _io():
    from epc.data import io  # lazily: the readers live in epc.data.io

    return io


def _require(path, what="file"):
    if not os.path.exists(path):
        raise EvalInputError(f"{path}: no such {what}")
    return path


def _find(base, rel_stem, exts, what):
    """base/rel_stem + the first extension that exists; error naming every path tried."""
    tried = [os.path.join(base, rel_stem + e) for e in exts]
    for p in tried:
        if os.path.isfile(p):
            return p
    raise EvalInputError(f"missing {what}: none of {', '.join(tried)} exists")


def _rel_files(root, pattern):
    files = sorted(glob.glob(os.path.join(root, "**", pattern), recursive=True))
    return [os.path.relpath(f, root) for f in files]


def _load_npy(path, allow_pickle=False):
    try:
        return np.load(path, allow_pickle=allow_pickle)
    except (OSError, ValueError) as e:
        raise EvalInputError(f"{path}: cannot be read as .npy ({e})") from None


def _read_flow_any(path):
    """Prediction flow from a KITTI PNG, a .flo or a .npy ((H, W, 2) or (2, H, W))."""
    io = _io()
    if path.endswith(".png"):
        return io.read_kitti_flow_png(path)[0]
    if path.endswith(".flo"):
        return io.read_flo(path)
    try:
        return ev.as_flow_hw2(_load_npy(path), path)
    except ValueError as e:
        raise EvalInputError(str(e)) from None


def _fmt(v, counts=False):
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return f"{v:.0f}" if counts and v.is_integer() else f"{v:.5f}"
    return str(v)


def print_table(title, rows, counts=False):
    """rows: list of (name, value); prints an aligned two-column table (counts: integers as such)."""
    print(title)
    width = max((len(k) for k, _ in rows), default=0)
    for k, v in rows:
        print(f"  {k:<{width}}  {_fmt(v, counts or k.startswith('n_'))}")


def _finish(args, result):
    """Prints result["metrics"] (and per-sequence blocks) and writes the JSON if asked."""
    print_table(f"{result['task']} ({result.get('benchmark', '')})".replace(" ()", ""),
                sorted(result["metrics"].items()))
    for name, m in result.get("per_sequence", {}).items():
        print_table(f"sequence {name}", sorted(m.items()), counts=False)
    print_table("protocol", sorted((k, str(v)) for k, v in result["protocol"].items()))
    print_table("counted", sorted(result["counts"].items()), counts=True)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2, allow_nan=True)
        print(f"wrote {args.out}")
    return result


# ----------------------------------------------------------------------------------------------------
# --checkpoint: the networks of a run on the benchmark's frames (epc.inference).
# ----------------------------------------------------------------------------------------------------

def _networks(args):
    """epc.inference.Networks of --checkpoint at --size (default the run's data size), loaded once."""
    if getattr(args, "_nets", None) is None:
        from epc import inference
        from epc.predict import parse_size

        size = parse_size(args.size) if args.size else None
        args._nets = inference.load(args.checkpoint, size, args.device)[1]
    return args._nets


def _by_name(ds, suffix=""):
    """stem -> the dataset sample named stem[:-len(suffix)]; error naming the stem when absent."""
    index = {n + suffix: i for i, n in enumerate(ds.names)}

    def get(stem):
        if stem not in index:
            raise EvalInputError(f"{stem}: GT file without input frames in the {type(ds).__name__} dataset")
        return ds[index[stem]]
    return get


def _kitti_flow_samples(args, need_K):
    """KittiFlow of --gt at the network size (flow needs no intrinsics: identity K without calib)."""
    from epc.data.kitti import KittiFlow

    calib = any(os.path.isdir(os.path.join(args.gt, d)) for d in ("calib_cam_to_cam", "calib"))
    nets = _networks(args)
    return nets, _by_name(KittiFlow(args.gt, *nets.size, K=None if calib or need_K else np.eye(3)), "_10")


def _ckpt_flow(args):
    """stem, GT size -> flow (H, W, 2) of the flow network on (frame t, t+1), upsampled with vector scaling."""
    if args.benchmark == "sintel":
        import warnings

        from epc.data.other import Sintel

        nets = _networks(args)
        root = os.path.normpath(args.gt)
        with warnings.catch_warnings():  # frames without flow GT are left out; the GT files drive the loop
            warnings.simplefilter("ignore")
            ds = Sintel(os.path.dirname(root), *nets.size, pass_name=args.sintel_pass,
                        split=os.path.basename(root), skip_bad=True)
        get = _by_name(ds)
    else:
        nets, get = _kitti_flow_samples(args, need_K=False)
    return lambda stem, size: nets.flow_at(get(stem), size)


def _ckpt_depth_pairs(args):
    """(name, gt depth, predicted depth at the network size) on KITTI raw frames (Velodyne GT)."""
    from epc.data.kitti import KittiRawSnippets, split_path

    nets = _networks(args)
    split = args.split_file or split_path("eigen", "test_files.txt")
    ds = KittiRawSnippets(_require(args.gt, "folder"), split, *nets.size, cameras=(2,), edge="repeat",
                          with_depth_gt=True, depth_cache_dir=args.gt_cache or None)
    if not len(ds):
        raise EvalInputError(f"{split}: no frame of the split found under {args.gt}")
    for i, name in enumerate(ds.names):
        s = ds[i]
        yield name, s["depth_gt"][0].double().numpy(), nets.depth(s["target"])[0, 0].double().numpy()


def _ckpt_trajectory(args, seq):
    """(gt poses, frame ids, chained MotionNet poses) of one KITTI odometry sequence."""
    from epc.data.kitti import KittiOdometry

    pose_path = _require(os.path.join(args.gt, "poses", f"{seq}.txt"))
    nets = _networks(args)
    ds = KittiOdometry(args.gt, [seq], *nets.size)
    if not len(ds):
        raise EvalInputError(f"{args.gt}/sequences/{seq}: fewer than 3 frames")
    est = nets.trajectory(ds[i] for i in range(len(ds)))
    first = int(ds[0]["frame_index"]) - 1
    return _io().read_kitti_poses(pose_path), np.arange(first, first + len(est)), est


def _hmp(nets, s, scale=None):
    """HMP of a KittiFlow sample, frame t against t+1: (depth_t, depth_t+1, flow t -> t+1, ParsedMotion),
    depths and pose translation multiplied by scale (None: network units)."""
    import torch

    from epc.hmp import parse_motion

    depth = nets.depth(torch.stack([s["target"], s["sources"][1]]))
    fw, bw = nets.flows(s["target"], s["sources"][1])
    T = nets.poses(s["target"], s["sources"][0], s["sources"][1])[:, 1].float()
    k = 1.0 if scale is None else scale
    T[:, :3, 3] *= k
    return depth * k, fw, parse_motion(depth[:1] * k, depth[1:] * k, fw, bw, s["K"][None], T, 0.0)


def _ckpt_moving(args):
    """stem, GT size -> (moving mask (H, W) bool, depth scale): HMP ||M_d|| > --moving-threshold of frame t
    against t+1, depth and pose median-scaled to the depth of disp_occ_0 (f * 0.54 m / d) where there."""
    import cv2

    from epc.inference import resize_map

    nets, get = _kitti_flow_samples(args, need_K=True)

    def predict(stem, size):
        s = get(stem)
        H0, W0 = size
        depth = nets.depth(s["target"])
        scale = None
        if "disp_gt" in s:
            fx = float(s["K"][0, 0]) * W0 / nets.size[1]
            gt = ev.disparity_to_depth(s["disp_gt"][0].double().numpy(), fx)
            valid = s["disp_valid"][0].numpy() & (gt > 0)
            if valid.any():
                scale = float(np.median(gt[valid]) / np.median(resize_map(depth[0], (H0, W0))[valid]))
        parsed = _hmp(nets, s, scale)[2]
        m = parsed.moving(args.moving_threshold)[0, 0].numpy().astype(np.uint8)
        return cv2.resize(m, (W0, H0), interpolation=cv2.INTER_NEAREST) > 0, scale
    return predict


MONO_SCENEFLOW = ("disp0 = f b / (k D_t); disp1 = f b / (k D1) with D1 the depth in frame t+1 of the point seen at "
                  "each pixel of t: D_t+1(p + F) where the HMP visibility V > 0.5, else the rigid z of T phi(p | D_t); "
                  "k = median(f b / disp_occ_0) / median(D_t) per image (epc.evaluate.mono_sceneflow_disparities, "
                  f"b = {ev.KITTI_BASELINE} m); flow = the flow network, upsampled with vector scaling")


def _ckpt_sceneflow(args):
    """stem, disp_occ_0 -> (disp0, disp1, flow) at the GT size, as MONO_SCENEFLOW says."""
    import torch

    from epc.inference import resize_map

    nets, get = _kitti_flow_samples(args, need_K=True)

    def predict(stem, disp0_gt):
        s = get(stem)
        size = disp0_gt.shape
        depth, fw, parsed = _hmp(nets, s)
        d1 = torch.where(parsed.visibility > 0.5, parsed.sampled_depth, parsed.projected_depth)
        fx = float(s["K"][0, 0]) * size[1] / nets.size[1]
        p0, p1, _ = ev.mono_sceneflow_disparities(resize_map(depth[0], size), resize_map(d1, size), disp0_gt, fx)
        return p0, p1, ev.upsample_flow(fw, size)[0].permute(1, 2, 0).double().numpy()
    return predict


def _ckpt_make3d_pairs(args):
    """(name, GT grid, depth of the 2:1 centre crop) on root/Test134 + root/Gridlaserdata (needs scipy)."""
    from epc.data.base import resize_image, to_chw as _chw
    from epc.data.other import Make3D

    nets = _networks(args)
    ds = Make3D(_require(args.gt, "folder"), None, None)
    for i, name in enumerate(ds.names):
        s = ds[i]
        crop = ev.make3d_crop_image(s["target"].permute(1, 2, 0).numpy())
        x = _chw(resize_image(crop, *nets.size))
        yield name, s["depth_gt"][0].double().numpy(), nets.depth(x)[0, 0].double().numpy()


# ----------------------------------------------------------------------------------------------------
# Tasks.
# ----------------------------------------------------------------------------------------------------

def _depth_pairs(gt, pred):
    """Yields (name, gt_depth, pred_array) for the depth layouts (see the depth help)."""
    io_stack = gt.endswith(".npz") or gt.endswith(".npy")
    if io_stack:
        # monodepth2's gt_depths.npz stores maps of several sizes as an object array under "data".
        g = _load_npy(_require(gt), allow_pickle=True)
        g = g["data"] if hasattr(g, "files") else g
        gts = [(f"{i:04d}", g[i]) for i in range(len(g))]
    else:
        rels = _rel_files(_require(gt, "folder"), "*.png") + _rel_files(gt, "*.npy")
        if not rels:
            raise EvalInputError(f"{gt}: no .png or .npy depth file found")
        gts = [(os.path.splitext(r)[0], os.path.join(gt, r)) for r in sorted(rels)]
    if os.path.isfile(pred):
        p = _load_npy(pred)
        p = p[p.files[0]] if hasattr(p, "files") else p
        p = p[:, 0] if p.ndim == 4 else p
        if len(p) != len(gts):
            raise EvalInputError(f"{pred}: holds {len(p)} predictions for {len(gts)} GT maps")
        preds = [p[i] for i in range(len(p))]
    else:
        _require(pred, "folder")
        preds = [_find(pred, name, (".npy",), "prediction") for name, _ in gts]
    for (name, g), p in zip(gts, preds):
        if isinstance(g, str):
            if g.endswith(".npy"):
                g = _load_npy(g)
            else:  # KITTI depth PNG: uint16, depth = value / 256, 0 = none
                g = _io().read_kitti_disparity_png(g)[0]  # the same encoding as disparity PNGs
        if isinstance(p, str):
            p = _load_npy(p)
        yield name, np.asarray(g, np.float64), np.squeeze(np.asarray(p, np.float64))


def run_depth(args):
    acc = ev.MeanAccumulator()
    if args.checkpoint:
        args.pred_kind = "depth"
    pairs = _ckpt_depth_pairs(args) if args.checkpoint else _depth_pairs(args.gt, args.pred)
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


def _kitti_flow_files(gt):
    _require(gt, "folder")
    occ_dir, noc_dir = os.path.join(gt, "flow_occ"), os.path.join(gt, "flow_noc")
    ref = occ_dir if os.path.isdir(occ_dir) else noc_dir
    if not os.path.isdir(ref):
        raise EvalInputError(f"{gt}: expected the KITTI layout flow_occ/*.png (and optionally flow_noc/, obj_map/)")
    names = sorted(os.path.basename(f) for f in glob.glob(os.path.join(ref, "*.png")))
    if not names:
        raise EvalInputError(f"{ref}: no flow PNG found")
    return occ_dir, noc_dir, names


def _pred_flow_path(pred, stem):
    for base in (pred, os.path.join(pred, "flow")):
        for ext in (".png", ".flo", ".npy"):
            if os.path.isfile(os.path.join(base, stem + ext)):
                return os.path.join(base, stem + ext)
    raise EvalInputError(f"missing prediction for {stem}: none of {pred}/{stem}.png|.flo|.npy "
                         f"(or {pred}/flow/...) exists")


def run_flow_kitti(args):
    io = _io()
    occ_dir, noc_dir, names = _kitti_flow_files(args.gt)
    acc = ev.kitti_flow_accumulator(args.benchmark, args.fl_mode)
    have_occ, have_noc = os.path.isdir(occ_dir), os.path.isdir(noc_dir)
    obj_dir = os.path.join(args.gt, "obj_map")
    have_obj = os.path.isdir(obj_dir) and args.benchmark == "kitti2015"
    if args.checkpoint:
        predict = _ckpt_flow(args)
    else:
        _require(args.pred, "folder")
        predict = lambda stem, size: _read_flow_any(_pred_flow_path(args.pred, stem))  # noqa: E731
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


def run_flow_flo(args):
    """Sintel (flow/**/*.flo + occlusions/) and Middlebury (**/*.flo, unknown > 1e9)."""
    io = _io()
    _require(args.gt, "folder")
    if args.checkpoint:
        predict = _ckpt_flow(args)
    else:
        _require(args.pred, "folder")
        predict = lambda stem, size: _read_flow_any(  # noqa: E731
            _find(args.pred, stem, (".flo", ".npy", ".png"), "prediction"))
    sintel = args.benchmark == "sintel"
    root = os.path.join(args.gt, "flow") if sintel else args.gt
    rels = _rel_files(_require(root, "folder"), "*.flo")
    if not rels:
        raise EvalInputError(f"{root}: no .flo file found")
    acc = ev.FlowAccumulator(fl_mode="pooled", epe_mode="pooled")
    for rel in rels:
        gt = io.read_flo(os.path.join(root, rel))
        stem = os.path.splitext(rel)[0]
        pred = predict(stem, gt.shape[:2])
        if sintel:
            occ = io.read_png_mask(_find(os.path.join(args.gt, "occlusions"), stem, (".png",), "occlusion mask"))
            inv = None
            if args.sintel_exclude_invalid:
                inv = io.read_png_mask(_find(os.path.join(args.gt, "invalid"), stem, (".png",), "invalid mask"))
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


def run_flow(args):
    if args.benchmark in ("kitti2015", "kitti2012"):
        return run_flow_kitti(args)
    return run_flow_flo(args)


def _read_poses_any(path):
    """12 floats per line, or kitti-odom-eval's "index + 12 floats": (frame_ids or None, poses)."""
    io = _io()
    _require(path)
    with open(path) as f:
        first = f.readline().split()
    if len(first) == 13:
        return io.read_kitti_poses_indexed(path)
    return None, io.read_kitti_poses(path)


def run_odometry(args):
    _require(args.gt, "folder")
    if args.checkpoint:
        where = os.path.join(args.gt, "poses")
        seqs = args.seqs or sorted(os.path.splitext(os.path.basename(p))[0]
                                   for p in glob.glob(os.path.join(where, "[0-9][0-9].txt"))
                                   if os.path.isdir(os.path.join(args.gt, "sequences", os.path.basename(p)[:2])))
    else:
        where = _require(args.pred, "folder")
        seqs = args.seqs or sorted(os.path.splitext(os.path.basename(p))[0]
                                   for p in glob.glob(os.path.join(args.pred, "[0-9][0-9].txt")))
    if not seqs:
        raise EvalInputError(f"{where}: no NN.txt pose file found")
    align = None if args.align == "none" else args.align
    per_seq, frames = {}, 0
    for s in seqs:
        if args.checkpoint:
            gt, ids, est = _ckpt_trajectory(args, s)
        else:
            _, gt = _read_poses_any(os.path.join(args.gt, f"{s}.txt"))
            ids, est = _read_poses_any(os.path.join(args.pred, f"{s}.txt"))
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


def run_segmentation(args):
    io = _io()
    _require(args.gt, "folder")
    if args.checkpoint:
        predict, scales = _ckpt_moving(args), []
    else:
        _require(args.pred, "folder")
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
            p = _find(args.pred, stem, (".png", ".npy"), "predicted mask")
            pred = io.read_png_mask(p) if p.endswith(".png") else _load_npy(p) > args.threshold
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


def run_sceneflow(args):
    io = _io()
    _require(args.gt, "folder")
    if args.checkpoint:
        predict = _ckpt_sceneflow(args)
    else:
        _require(args.pred, "folder")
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
            p0 = est_disp(_require(os.path.join(args.pred, "disp_0", name)))
            p1 = est_disp(_require(os.path.join(args.pred, "disp_1", name)))
            pf = io.read_kitti_flow_png(_require(os.path.join(args.pred, "flow", name)))[0]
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
                         **({"mono_disparities": MONO_SCENEFLOW} if args.checkpoint else {})}}


def run_make3d(args):
    _require(args.gt, "folder")
    if args.checkpoint:
        args.pred_full_image = False
        pairs = _ckpt_make3d_pairs(args)
    else:
        _require(args.pred, "folder")
        rels = _rel_files(args.gt, "*.npy")
        if not rels:
            raise EvalInputError(f"{args.gt}: no .npy GT grid found (55 x 305 depth, metres)")
        pairs = ((rel, _load_npy(os.path.join(args.gt, rel)),
                  np.squeeze(_load_npy(_find(args.pred, os.path.splitext(rel)[0], (".npy",), "prediction"))))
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


def run_synthetic(args):
    """A trained run on the held-out synthetic worlds of its configuration (epc.synthetic_eval)."""
    if not args.checkpoint:
        raise EvalInputError("synthetic: --checkpoint RUN_DIR (an epc.train run directory) is required")
    from epc.inference import Networks
    from epc.synthetic_eval import PROTOCOL as SYNTHETIC_PROTOCOL, baselines, evaluate_networks
    from epc.train import build_datasets, load_run

    config, nets = load_run(args.checkpoint)
    if config.data.source != "synthetic":
        raise EvalInputError(f"synthetic: {args.checkpoint} was trained on {config.data.source!r} data")
    train_set, test_set = build_datasets(config)
    result = evaluate_networks(Networks(nets, (config.data.height, config.data.width)), test_set,
                               config.data.batch_size)
    base = baselines(train_set, test_set)
    metrics = {f"{task}.{k}": v for task, values in result.items() for k, v in values.items()}
    metrics.update({f"baseline.{task}.{k}": v for task, values in base.items() for k, v in values.items()})
    return {"task": "synthetic", "benchmark": "held-out synthetic worlds", "metrics": metrics,
            "counts": {"snippets": float(len(test_set)), "sequences": float(len(test_set.sequences))},
            "protocol": dict(SYNTHETIC_PROTOCOL)}


CHECKPOINT_TASKS = ("depth", "flow", "odometry", "segmentation", "sceneflow", "make3d", "synthetic")

TASKS = {"depth": run_depth, "flow": run_flow, "odometry": run_odometry, "segmentation": run_segmentation,
         "sceneflow": run_sceneflow, "make3d": run_make3d, "synthetic": run_synthetic}


def build_parser():
    p = argparse.ArgumentParser(prog="python -m epc.eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="task", required=True, metavar="TASK")

    def add(name, help_, gt_help, pred_help):
        s = sub.add_parser(name, help=help_, description=help_)
        s.add_argument("--gt", required=name != "synthetic", help=gt_help)
        s.add_argument("--pred", help=pred_help)
        s.add_argument("--checkpoint", help="synthetic: an epc.train run directory" if name == "synthetic"
                       else "an epc.train run directory (or checkpoint.pt): run its networks on the benchmark "
                       "instead of --pred" + ("" if name in CHECKPOINT_TASKS else f" ({NOT_AVAILABLE})"))
        s.add_argument("--out", help="write the result as JSON to this path")
        if name != "synthetic":
            s.add_argument("--size", metavar="HxW", help="--checkpoint: network input size, multiples of 8 "
                           "(default the run's data.height x data.width)")
            s.add_argument("--device", default="cpu", help="--checkpoint: torch device (default cpu)")
        return s

    s = add("depth", "KITTI Eigen depth (per image, then mean; SfMLearner / monodepth2 protocol)",
            "folder of GT depth maps (.png uint16 = metres * 256, 0 = none; or .npy metres), or monodepth2's "
            "gt_depths.npz / a .npy stack (N, H, W)",
            "folder of .npy predictions named like the GT files (relative path, .npy), or one .npy/.npz stack "
            "(N, h, w) in the GT order")
    s.add_argument("--pred-kind", choices=("depth", "disparity"), default="depth",
                   help="the prediction is depth, or inverse depth (disparity: depth = 1 / value)")
    s.add_argument("--resize", choices=("depth", "disparity"), default="depth",
                   help="resize depth (SfMLearner, default) or disparity (monodepth2) to the GT size")
    s.add_argument("--cap", type=float, default=ev.MAX_DEPTH,
                   help="max GT depth and clamp, metres (80; 50 for cap-50 rows)")
    s.add_argument("--no-garg-crop", action="store_true", help="evaluate the whole image")
    s.add_argument("--no-median-scaling", action="store_true", help="stereo / metric: no per-image median scaling")
    s.add_argument("--gt-cache", default="~/.cache/epc/kitti_depth_gt",
                   help="--checkpoint: where the velodyne GT depth maps are cached (empty string: no cache)")
    s.add_argument("--split-file", help="--checkpoint: KITTI raw frame list (default the shipped "
                   "eigen/test_files.txt, 697 frames); --gt is then the KITTI raw root")

    s = add("flow", "optical flow: KITTI 2012/2015 (noc/occ/all, Fl pooled and per image), Sintel, Middlebury",
            "GT folder: KITTI flow_occ/, flow_noc/, obj_map/ (*.png); Sintel flow/**/*.flo + occlusions/ "
            "(+ invalid/); Middlebury **/*.flo",
            "folder of predictions named like the GT files: KITTI PNG, .flo or .npy ((H, W, 2) or (2, H, W)); "
            "smaller predictions are upsampled with vector scaling")
    s.add_argument("--benchmark", choices=("kitti2015", "kitti2012", "sintel", "middlebury"), default="kitti2015")
    s.add_argument("--fl-mode", choices=("pooled", "per_image"), default=None,
                   help="which Fl is reported as fl_* (both are always in the output): default pooled for "
                        "kitti2015 (official devkit), per_image for kitti2012")
    s.add_argument("--sintel-exclude-invalid", action="store_true",
                   help="Sintel: leave out the pixels of invalid/ (default: every pixel counts)")
    s.add_argument("--sintel-pass", choices=("clean", "final"), default="final",
                   help="Sintel --checkpoint: the rendering pass whose frames are fed (default final)")

    s = add("odometry", "KITTI odometry: t_err / r_err (devkit segments), ATE / RPE (kitti-odom-eval), 5-frame ATE",
            "folder of GT pose files NN.txt (12 floats per line)",
            "folder of estimated pose files NN.txt (12 floats, or frame index + 12 floats)")
    s.add_argument("--align", choices=("none",) + ev.ALIGNMENTS, default="none",
                   help="kitti-odom-eval alignment before the metrics (none = KITTI devkit)")
    s.add_argument("--seqs", nargs="*", help="sequences, e.g. 09 10 (default: every NN.txt in --pred)")

    s = add("segmentation", "moving-object segmentation on KITTI 2015 obj_map (2 classes, pooled confusion matrix)",
            "folder holding obj_map/*.png (or the PNGs themselves)",
            "folder of masks named like the GT: PNG (> 0 = moving) or .npy (> --threshold)")
    s.add_argument("--threshold", type=float, default=0.5, help="threshold of .npy mask probabilities (default 0.5)")
    s.add_argument("--moving-threshold", type=float, default=ev.KITTI_MOVING_THRESHOLD,
                   help="--checkpoint: the HMP's ||M_d|| above which a pixel is moving (default: the KITTI "
                        f"protocol's {ev.KITTI_MOVING_THRESHOLD:g}, the paper's; metres where disp_occ_0 gives the scale)")

    add("sceneflow", "KITTI 2015 scene flow D1 / D2 / FL / SF (pooled, bg / fg / all)",
        "folder with disp_occ_0/, disp_occ_1/, flow_occ/ (obj_map/ optional); --checkpoint: also image_2/ "
        "and calib_cam_to_cam/ (the KITTI 2015 training folder)",
        "folder in the KITTI submission layout: disp_0/, disp_1/, flow/ (PNGs)")

    s = add("make3d", "Make3D C1 (per image, median scaling, < 70 m)",
            "folder of .npy GT grids (55, 305), metres (Position3DGrid[..., 3] of the .mat files); --checkpoint: "
            "the Make3D root (Test134/img-*.jpg, Gridlaserdata/depth_sph_corr-*.mat; needs scipy)",
            "folder of .npy depth predictions named like the GT")
    s.add_argument("--pred-full-image", action="store_true",
                   help="predictions cover the full image (default: the 2:1 centre crop)")

    add("synthetic", "a trained run (--checkpoint RUN_DIR) on its held-out synthetic worlds", "unused", "unused")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        if args.task != "synthetic":
            if args.checkpoint and args.pred:
                raise EvalInputError("give --pred or --checkpoint, not both")
            if args.checkpoint and (args.task not in CHECKPOINT_TASKS or getattr(args, "benchmark", "") == "middlebury"):
                raise EvalInputError(f"--checkpoint: {NOT_AVAILABLE}")
            if not args.checkpoint and not args.pred:
                raise EvalInputError("--pred DIR (or --checkpoint RUN_DIR) is required")
        result = TASKS[args.task](args)
        if args.checkpoint and args.task != "synthetic":
            h, w = args._nets.size
            result["protocol"]["predictions"] = (f"checkpoint {args.checkpoint}: networks run at {h}x{w} "
                                                 "(eval mode, no gradient), resized to the GT size")
    except (OSError, ValueError) as e:  # missing / unreadable files name themselves
        print(f"epc.eval {args.task}: error: {e}", file=sys.stderr)
        return 2
    _finish(args, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
