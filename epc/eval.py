"""Command line of the benchmarks: `python -m epc.eval TASK --gt DIR --pred DIR [--json result.json]`.

Tasks: depth, flow, odometry, segmentation, sceneflow, make3d (folders of predictions in the standard file
formats, scored by epc.metrics) and synthetic. Each prints a table and, with --json FILE, writes a JSON of the
metrics, the protocol variant that ran and the frames / pixels counted; `TASK -h` gives each task's layouts.

`synthetic --checkpoint RUN_DIR` runs a trained epc.train run on the held-out synthetic worlds of its
configuration. Every other task (flow: kitti2015, kitti2012, sintel) takes --checkpoint RUN_DIR instead of
--pred: the run's networks (eval mode, no gradient) run on the benchmark's frames at the run's network size
(data.height x data.width, or --size HxW), scored by the same code as --pred; "protocol" says so. --gt is then
the benchmark folder (KITTI: training/ with image_2/, calib_cam_to_cam/; Sintel: training/), for odometry the
KITTI odometry root (sequences/, poses/), for make3d the Make3D root (Test134/, Gridlaserdata/; needs scipy; the
network sees the 2:1 centre crop), for depth the KITTI raw root (or --data-root; frames of --split-file, default
the Eigen test list, GT from the Velodyne scans). A stereo run's depth (data.stereo) is metric: scored without
median scaling unless --median-scaling. Not available yet: --checkpoint with flow --benchmark middlebury.
"""
import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any

from . import metrics as ev
from .protocols.benchmarks import (CHECKPOINT_TASKS, KITTI_DEPTH_GT_CACHE, NOT_AVAILABLE, TASKS, print_result,
                                   score_synthetic, write_result)
from .protocols.files import EvalInputError
from .protocols.synthetic import SEGMENTATION_INPUTS, segmentation_truth
from .runs import load_networks, parse_size


def _segmentation_inputs(text: str) -> tuple[str, ...]:
    try:
        return segmentation_truth(text.split(","))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _task_parser(sub: argparse._SubParsersAction, name: str, help_: str, gt_help: str, pred_help: str
                 ) -> argparse.ArgumentParser:
    """A benchmark's sub-command: its ground truth, then prediction files or a run's networks."""
    s = sub.add_parser(name, help=help_, description=help_)
    s.add_argument("--gt", required=name != "depth", help=gt_help)
    s.add_argument("--pred", help=pred_help)
    s.add_argument("--checkpoint", help="an epc.train run directory (or checkpoint.pt): run its networks on the "
                   "benchmark instead of --pred" + ("" if name in CHECKPOINT_TASKS else f" ({NOT_AVAILABLE})"))
    s.add_argument("--json", metavar="FILE", help="write the result as JSON to FILE")
    s.add_argument("--out", dest="old_json", metavar="FILE", help=argparse.SUPPRESS)   # --json's former name
    s.add_argument("--size", metavar="HxW", help="--checkpoint: network input size, multiples of 8 "
                   "(default the run's data.height x data.width)")
    s.add_argument("--device", default="cpu", help="--checkpoint: torch device (default cpu)")
    return s


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m epc.eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="task", required=True, metavar="TASK")
    s = _task_parser(sub, "depth", "KITTI Eigen depth (per image, then mean; SfMLearner / monodepth2 protocol)",
                     "folder of GT depth maps (.png uint16 = metres * 256, 0 = none; or .npy metres), or monodepth2's"
                     " gt_depths.npz / a .npy stack (N, H, W); with --checkpoint the KITTI raw root, as --data-root",
                     "folder of .npy predictions named like the GT files (relative path, .npy), or one .npy/.npz "
                     "stack (N, h, w) in the GT order")
    s.add_argument("--pred-kind", choices=("depth", "disparity"), default="depth",
                   help="the prediction is depth, or inverse depth (disparity: depth = 1 / value)")
    s.add_argument("--resize", choices=("depth", "disparity"), default="depth",
                   help="resize depth (SfMLearner, default) or disparity (monodepth2) to the GT size")
    s.add_argument("--cap", type=float, default=ev.MAX_DEPTH,
                   help="max GT depth and clamp, metres (80; 50 for cap-50 rows)")
    s.add_argument("--no-garg-crop", action="store_true", help="evaluate the whole image")
    s.add_argument("--median-scaling", action=argparse.BooleanOptionalAction, default=None,
                   help="per-image median scaling; --no-median-scaling scores metric depth (default: on, but off for "
                        "--checkpoint of a stereo run, data.stereo, whose depth is metric)")
    s.add_argument("--gt-cache", default=KITTI_DEPTH_GT_CACHE,
                   help="--checkpoint: where the velodyne GT depth maps are cached (empty string: no cache)")
    s.add_argument("--data-root", metavar="KITTI_RAW", help="--checkpoint: the KITTI raw root (DATE/calib_*.txt, "
                   "DATE/DRIVE_sync/image_02/data/*.png, velodyne_points/data/*.bin; --gt is accepted for it too)")
    s.add_argument("--split-file", help="--checkpoint: KITTI raw frame list (default the shipped "
                   "eigen/test_files.txt, 697 frames) under --data-root")
    s = _task_parser(sub, "flow", "optical flow: KITTI 2012/2015 (noc/occ/all, Fl pooled and per image), Sintel, "
                     "Middlebury", "GT folder: KITTI flow_occ/, flow_noc/, obj_map/ (*.png); Sintel flow/**/*.flo + "
                     "occlusions/ (+ invalid/); Middlebury **/*.flo", "folder of predictions named like the GT files: "
                     "KITTI PNG, .flo or .npy ((H, W, 2) or (2, H, W)); smaller predictions are upsampled with vector "
                     "scaling")
    s.add_argument("--benchmark", choices=("kitti2015", "kitti2012", "sintel", "middlebury"), default="kitti2015")
    s.add_argument("--fl-mode", choices=("pooled", "per_image"), default=None,
                   help="which Fl is reported as fl_* (both are always in the output): default pooled for "
                        "kitti2015 (official devkit), per_image for kitti2012")
    s.add_argument("--sintel-exclude-invalid", action="store_true",
                   help="Sintel: leave out the pixels of invalid/ (default: every pixel counts)")
    s.add_argument("--sintel-pass", choices=("clean", "final"), default="final",
                   help="Sintel --checkpoint: the rendering pass whose frames are fed (default final)")
    s = _task_parser(sub, "odometry", "KITTI odometry: t_err / r_err (devkit segments), ATE / RPE (kitti-odom-eval), "
                     "5-frame ATE", "folder of GT pose files NN.txt (12 floats per line)",
                     "folder of estimated pose files NN.txt (12 floats, or frame index + 12 floats)")
    s.add_argument("--align", choices=("none",) + ev.ALIGNMENTS, default="none",
                   help="kitti-odom-eval alignment before the metrics (none = KITTI devkit)")
    s.add_argument("--seqs", nargs="*", help="sequences, e.g. 09 10 (default: every NN.txt in --pred)")
    s = _task_parser(sub, "segmentation", "moving-object segmentation on KITTI 2015 obj_map (2 classes, pooled "
                     "confusion matrix)", "folder holding obj_map/*.png (or the PNGs themselves)",
                     "folder of masks named like the GT: PNG (> 0 = moving) or .npy (> --threshold)")
    s.add_argument("--threshold", type=float, default=0.5, help="threshold of .npy mask probabilities (default 0.5)")
    s.add_argument("--moving-threshold", type=float, default=ev.KITTI_MOVING_THRESHOLD,
                   help="--checkpoint: the HMP's ||M_d|| above which a pixel is moving (default: the KITTI "
                        f"protocol's {ev.KITTI_MOVING_THRESHOLD:g}, the paper's; metres where disp_occ_0 gives the scale)")
    _task_parser(sub, "sceneflow", "KITTI 2015 scene flow D1 / D2 / FL / SF (pooled, bg / fg / all)",
                 "folder with disp_occ_0/, disp_occ_1/, flow_occ/ (obj_map/ optional); --checkpoint: also image_2/ "
                 "and calib_cam_to_cam/ (the KITTI 2015 training folder)",
                 "folder in the KITTI submission layout: disp_0/, disp_1/, flow/ (PNGs)")
    s = _task_parser(sub, "make3d", "Make3D C1 (per image, median scaling, < 70 m)", "folder of .npy GT grids "
                     "(55, 305), metres (Position3DGrid[..., 3] of the .mat files); --checkpoint: the Make3D root "
                     "(Test134/img-*.jpg, Gridlaserdata/depth_sph_corr-*.mat; needs scipy)",
                     "folder of .npy depth predictions named like the GT")
    s.add_argument("--pred-full-image", action="store_true",
                   help="predictions cover the full image (default: the 2:1 centre crop)")
    help_ = "a trained run (--checkpoint RUN_DIR) on its held-out synthetic worlds"
    s = sub.add_parser("synthetic", help=help_, description=help_)
    s.add_argument("--checkpoint", required=True, metavar="RUN_DIR", help="the epc.train run directory (or its "
                   "checkpoint.pt) of a run on synthetic data (data.source synthetic), scored on the held-out worlds "
                   "of its configuration")
    s.add_argument("--json", metavar="FILE", help="write the result as JSON to FILE")
    s.add_argument("--out", dest="old_json", metavar="FILE", help=argparse.SUPPRESS)
    s.add_argument("--truth", type=_segmentation_inputs, default=(), metavar="INPUTS",
                   help="segmentation only: take these HMP inputs from the ground truth instead of the networks, "
                        f"comma-separated of {','.join(SEGMENTATION_INPUTS)} (which input limits the moving mask)")
    s.add_argument("--error-scale", type=float, default=1.0, metavar="S",
                   help="segmentation only: the other HMP inputs moved toward the ground truth, their errors S "
                        "times the networks' (0 = the truth, default 1): how good the networks must be for the mask")
    return p


def _check_sources(args: argparse.Namespace) -> None:
    """A benchmark scores --pred files or a --checkpoint's networks; depth's --data-root goes with --checkpoint."""
    if args.task == "depth" and args.data_root and not args.checkpoint:
        raise EvalInputError("--data-root: the KITTI raw root goes with --checkpoint RUN; prediction files "
                             "are scored with --gt GT --pred PRED")
    if args.task == "depth" and args.data_root and args.gt:
        raise EvalInputError("give --data-root or --gt, not both (with --checkpoint both name the KITTI raw root)")
    if args.task == "depth" and not (args.data_root or args.gt):
        raise EvalInputError("--gt GT is required (with --checkpoint: --data-root KITTI_RAW_ROOT)")
    if args.checkpoint and args.pred:
        raise EvalInputError("give --pred or --checkpoint, not both")
    if args.checkpoint and (args.task not in CHECKPOINT_TASKS or getattr(args, "benchmark", "") == "middlebury"):
        raise EvalInputError(f"--checkpoint: {NOT_AVAILABLE}")
    if not args.checkpoint and not args.pred:
        raise EvalInputError("--pred DIR (or --checkpoint RUN_DIR) is required")


# Each benchmark's options as the keywords of its protocol, TASKS[task] (stereo: --checkpoint names a stereo run).
OPTIONS: dict[str, Callable[[argparse.Namespace, bool], dict[str, Any]]] = {
    "depth": lambda a, stereo: dict(pred_kind=a.pred_kind, resize=a.resize, cap=a.cap, garg_crop=not a.no_garg_crop,
                                    split_file=a.split_file, gt_cache=a.gt_cache or None,
                                    # a stereo run's depth is metric: median-scaled only if --median-scaling
                                    median_scaling=not stereo if a.median_scaling is None else a.median_scaling),
    "flow": lambda a, stereo: dict(benchmark=a.benchmark, fl_mode=a.fl_mode, sintel_pass=a.sintel_pass,
                                   sintel_exclude_invalid=a.sintel_exclude_invalid),
    "odometry": lambda a, stereo: dict(align=a.align, seqs=a.seqs),
    "segmentation": lambda a, stereo: dict(threshold=a.threshold, moving_threshold=a.moving_threshold),
    "sceneflow": lambda a, stereo: {},
    "make3d": lambda a, stereo: dict(pred_full_image=a.pred_full_image)}


def _score(args: argparse.Namespace) -> dict[str, Any]:
    """The task's result; with --checkpoint "protocol" names the run and the size its networks ran at."""
    if args.task == "synthetic":
        return score_synthetic(args.checkpoint, truth=args.truth, error_scale=args.error_scale)
    _check_sources(args)
    config, nets = (load_networks(args.checkpoint, parse_size(args.size) if args.size else None, args.device)
                    if args.checkpoint else (None, None))
    stereo = config is not None and config.data.stereo
    gt = getattr(args, "data_root", None) or args.gt   # depth: --data-root or --gt, the KITTI raw root
    result = TASKS[args.task](gt, args.pred, nets, **OPTIONS[args.task](args, stereo))
    if stereo and args.task == "depth":
        result["protocol"]["run_depth"] = "metric (a stereo run, data.stereo): median scaling only if --median-scaling"
    if nets is not None:
        result["protocol"]["predictions"] = (f"checkpoint {args.checkpoint}: networks run at {nets.size[0]}x"
                                             f"{nets.size[1]} (eval mode, no gradient), resized to the GT size")
    return result


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.old_json and args.json:
        print(f"epc.eval {args.task}: error: give --json FILE (or its former name --out), not both", file=sys.stderr)
        return 2
    if args.old_json:
        print("epc.eval: warning: --out FILE is deprecated, use --json FILE", file=sys.stderr)
    try:
        result = _score(args)
    except (OSError, ValueError) as e:  # missing / unreadable files name themselves
        print(f"epc.eval {args.task}: error: {e}", file=sys.stderr)
        return 2
    print_result(result)
    if args.json or args.old_json:
        print(f"wrote {write_result(result, args.json or args.old_json)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
