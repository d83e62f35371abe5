"""Command line of the benchmarks: `python -m epc.eval TASK --gt DIR --pred DIR [--json result.json]`.

Tasks: depth, flow, odometry, segmentation, sceneflow, make3d (folders of predictions in the standard
file formats, scored by epc.metrics) and synthetic. Each prints a table and, with --json FILE, writes
a JSON holding the metrics, the protocol variant that ran and the numbers of frames / pixels counted
(--out FILE, its former name, still works with a warning).
Run `python -m epc.eval TASK -h` for the layouts each task expects.

`synthetic --checkpoint RUN_DIR` runs a trained epc.train run on the held-out synthetic worlds of
its configuration. Every other task (flow: kitti2015, kitti2012, sintel) takes --checkpoint RUN_DIR
instead of --pred: the networks of the run (eval mode, no gradient) run on
the benchmark's frames at the run's network size (data.height x data.width, or --size HxW) and the
predictions are scored by the same code as --pred (epc.protocols); "protocol" says so. For depth,
--data-root is the KITTI raw root (frames of --split-file, default the shipped Eigen test list, GT
from the Velodyne scans; --gt is accepted for it too); for odometry the KITTI odometry root (sequences/, poses/); for flow, segmentation
and sceneflow the benchmark folder (KITTI: training/ with image_2/, calib_cam_to_cam/; Sintel:
training/); for make3d the Make3D root (Test134/img-*.jpg, Gridlaserdata/*.mat; needs scipy; the
network sees the 2:1 centre crop). Not available yet: --checkpoint with flow --benchmark middlebury.
"""
import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from typing import Any

from . import metrics as ev
from .protocols.benchmarks import CHECKPOINT_TASKS, NOT_AVAILABLE, TASKS, kitti_raw_root
from .protocols.files import EvalInputError
from .protocols.synthetic import SEGMENTATION_INPUTS, segmentation_truth
from .runs import load_networks, parse_size


def _fmt(v, counts=False):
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


def _finish(args, result):
    """Prints result["metrics"] (and per-sequence blocks) and writes the JSON if asked."""
    print_table(f"{result['task']} ({result.get('benchmark', '')})".replace(" ()", ""),
                sorted(result["metrics"].items()))
    for name, m in result.get("per_sequence", {}).items():
        print_table(f"sequence {name}", sorted(m.items()), counts=False)
    print_table("protocol", sorted((k, str(v)) for k, v in result["protocol"].items()))
    print_table("counted", sorted(result["counts"].items()), counts=True)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2, allow_nan=True)
        print(f"wrote {args.json}")
    return result


def _segmentation_inputs(text: str) -> tuple[str, ...]:
    try:
        return segmentation_truth(text.split(","))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m epc.eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="task", required=True, metavar="TASK")

    def add(name, help_, gt_help, pred_help):
        s = sub.add_parser(name, help=help_, description=help_)
        s.add_argument("--gt", required=name not in ("synthetic", "depth"), help=gt_help)
        s.add_argument("--pred", help=pred_help)
        s.add_argument("--checkpoint", help="synthetic: an epc.train run directory" if name == "synthetic"
                       else "an epc.train run directory (or checkpoint.pt): run its networks on the benchmark "
                       "instead of --pred" + ("" if name in CHECKPOINT_TASKS else f" ({NOT_AVAILABLE})"))
        s.add_argument("--json", metavar="FILE", help="write the result as JSON to FILE")
        s.add_argument("--out", dest="old_json", metavar="FILE", help=argparse.SUPPRESS)   # --json's former name
        if name != "synthetic":
            s.add_argument("--size", metavar="HxW", help="--checkpoint: network input size, multiples of 8 "
                           "(default the run's data.height x data.width)")
            s.add_argument("--device", default="cpu", help="--checkpoint: torch device (default cpu)")
        return s

    s = add("depth", "KITTI Eigen depth (per image, then mean; SfMLearner / monodepth2 protocol)",
            "folder of GT depth maps (.png uint16 = metres * 256, 0 = none; or .npy metres), or monodepth2's "
            "gt_depths.npz / a .npy stack (N, H, W); with --checkpoint the KITTI raw root, as --data-root",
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
    s.add_argument("--data-root", metavar="KITTI_RAW", help="--checkpoint: the KITTI raw root "
                   "(DATE/calib_cam_to_cam.txt, calib_velo_to_cam.txt, DATE/DRIVE_sync/image_02/data/*.png, "
                   "velodyne_points/data/*.bin; --gt is accepted for it too)")
    s.add_argument("--split-file", help="--checkpoint: KITTI raw frame list (default the shipped "
                   "eigen/test_files.txt, 697 frames) under --data-root")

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

    s = add("synthetic", "a trained run (--checkpoint RUN_DIR) on its held-out synthetic worlds", "unused", "unused")
    s.add_argument("--truth", type=_segmentation_inputs, default=(), metavar="INPUTS",
                   help="segmentation only: take these HMP inputs from the ground truth instead of the networks, "
                        f"comma-separated of {','.join(SEGMENTATION_INPUTS)} (which input limits the moving mask)")
    s.add_argument("--error-scale", type=float, default=1.0, metavar="S",
                   help="segmentation only: the other HMP inputs moved toward the ground truth, their errors S "
                        "times the networks' (0 = the truth, default 1): how good the networks must be for the mask")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.old_json:
        if args.json:
            print(f"epc.eval {args.task}: error: give --json FILE (or its former name --out), not both", file=sys.stderr)
            return 2
        print("epc.eval: warning: --out FILE is deprecated, use --json FILE", file=sys.stderr)
        args.json = args.old_json
    try:
        if args.task == "depth":
            args.gt = kitti_raw_root(args)
        if args.task != "synthetic":
            if args.checkpoint and args.pred:
                raise EvalInputError("give --pred or --checkpoint, not both")
            if args.checkpoint and (args.task not in CHECKPOINT_TASKS or getattr(args, "benchmark", "") == "middlebury"):
                raise EvalInputError(f"--checkpoint: {NOT_AVAILABLE}")
            if not args.checkpoint and not args.pred:
                raise EvalInputError("--pred DIR (or --checkpoint RUN_DIR) is required")
        nets = None
        if args.checkpoint and args.task != "synthetic":
            nets = load_networks(args.checkpoint, parse_size(args.size) if args.size else None, args.device)[1]
        result = TASKS[args.task](args, nets)
        if nets is not None:
            h, w = nets.size
            result["protocol"]["predictions"] = (f"checkpoint {args.checkpoint}: networks run at {h}x{w} "
                                                 "(eval mode, no gradient), resized to the GT size")
    except (OSError, ValueError) as e:  # missing / unreadable files name themselves
        print(f"epc.eval {args.task}: error: {e}", file=sys.stderr)
        return 2
    _finish(args, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
