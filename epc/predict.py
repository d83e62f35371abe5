"""Prediction on your own images and videos: ``python -m epc.predict``.

    python -m epc.predict --checkpoint runs/default --input frame.png --out pred/      # depth only
    python -m epc.predict --checkpoint runs/default --input my_drive/ --out pred/      # folder of frames
    python -m epc.predict --checkpoint runs/default/checkpoint.pt --input drive.mp4 --out pred/ \\
        --fov 90 --size 128x416 --stride 2 --max-frames 500

--input is an image file, a folder of frames (png/jpg/jpeg/bmp, sorted by file name) or a video
file (anything cv2.VideoCapture decodes).
--stride K takes every K-th frame (0, K, 2K, ...), --max-frames N at most N of them. Every
frame is resized to the network size (the checkpoint's data.height x data.width, or --size HxW,
multiples of 8) and the results are resized back to the input size (flow vectors rescaled).
The frames of a folder are all decoded once before any network runs: an unreadable frame, or
one of another size than the first, stops there naming the file. A video whose header promises
more frames than it decodes gets a one-line warning.

Written to --out, per frame t: t is the file name without extension for an image or a folder's
frames (depth/frame_0001.png), the zero-padded index in the video for a video's (000000, 000001,
...; with --stride 2: 000000, 000002, ...):

    depth/t.png           colour-mapped depth (inverse depth, INFERNO; near = bright)
    depth/t.npy           float32 (H, W) depth at the input size, in the network's (unknown) scale

and, for every frame that has a next frame (all but the last):

    flow/t.png            flow t -> t+1, Middlebury colour wheel
    flow/t_kitti.png      the same flow as a KITTI flow PNG (16 bit, every pixel valid)
    flow/t.npy            float32 (H, W, 2) flow t -> t+1 in input pixels (what the PNG encodes)
    visibility/t.png      the HMP visibility V of frame t in frame t+1: pixels with V < 1
                          (occluded in t+1) tinted blue, in proportion to 1 - V
    moving/t.png          the soft moving-object mask S (alpha_s = --alpha-s, default 0.01), tinted red
    moving/t_mask.png     the binary moving mask, tinted red, and moving/t_mask.npy (bool, input size):
                          the run's calibrated rule, the mask its evaluation scores (eval.json
                          "segmentation_calibrated"): a statistic of the HMP (the run's
                          segmentation_statistic) above the threshold chosen on the validation worlds,
                          the depth in metres by the run's scale (the validation worlds' median
                          gt / pred; 1 for stereo-trained depth). A run without one (KITTI, own
                          footage, a checkpoint inside a stage) uses the paper's ||M_d|| > 3.
                          --moving-threshold replaces the threshold, in the rule's unit.
    summary/t.png         image, depth, flow, occlusion and moving mask side by side, with the colour
                          scales of depth and flow fixed by the first frame (no flicker in a video)

and, for a sequence (2+ frames):

    trajectory.txt        camera-to-world poses, KITTI format (12 numbers a line, one line per
                          frame in order, the first frame the identity), in the network's depth scale
    trajectory.png        top view (x-z plane, x right, z forward up the picture) of the path

The chain is P_0 = I, P_{t+1} = P_t @ inv(T_{t->t+1}), with T_{t->t+1} the "next" pose of
MotionNet on the triplet (t-1, t, t+1); the first step is inv(T_{1->0}) of the triplet (0, 1, 2),
as the evaluation chains it. A 2-frame input has no such triplet: frame 0 stands in for its own
previous frame, the triplet (0, 0, 1). The last frame needs no triplet of its own.

and meta.json: the input and network sizes, the intrinsics, the depth's scale and unit, the moving
mask's statistic, threshold and scale, and the frames written. --video FILE.mp4 writes the summary
pictures as an MPEG-4 video (--fps, default the input video's rate or 10); --ply writes ply/t.ply, a
coloured point cloud of each frame's depth (in metres where the run knows its scale).

Intrinsics (at the input size): --intrinsics fx,fy,cx,cy, else a pinhole with horizontal field
of view --fov-deg, else the run's own (data.intrinsics, data.fov_deg, the KITTI-like camera of a
synthetic or KITTI run, else a 75-degree field of view), scaled to the network size.
A single image gives depth only. Runs on the CPU unless --device says otherwise, without
gradient; a progress bar goes to stderr (--no-progress turns it off). Bad arguments, an
unreadable input or checkpoint exit with code 2 and a message naming the problem. Ctrl-C stops
after the outputs written so far, writes the trajectory of the frames done, says where it stopped
and exits with code 130.
"""
import argparse
import itertools
import os
import sys
from collections.abc import Sequence

import torch

from .data.base import intrinsics_from_fov
from .prediction import (FrameSource, InputError, PredictOutputs, Predictor, choose_mask_rule, parse_intrinsics,
                         print_report, run_intrinsics)
from .runs import parse_size


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m epc.predict", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="run directory of epc.train, its checkpoint.pt, or a "
                        "weights.pt of epc.export")
    parser.add_argument("--input", required=True, help="image file, folder of frames, or video file")
    parser.add_argument("--out", required=True, help="output folder (created; existing files are overwritten)")
    k = parser.add_mutually_exclusive_group()
    k.add_argument("--fov-deg", "--fov", dest="fov", type=float, help="horizontal field of view in degrees "
                   "(data.fov_deg; default: the run's intrinsics)")
    k.add_argument("--intrinsics", metavar="FX,FY,CX,CY", help="pinhole intrinsics in pixels of the input size "
                   "(data.intrinsics)")
    parser.add_argument("--size", metavar="HxW", help="network input size (default: the run's data.height x "
                        "data.width)")
    parser.add_argument("--stride", type=int, default=1, metavar="K", help="every K-th frame of a video or folder "
                        "(default 1: every frame)")
    parser.add_argument("--max-frames", type=int, metavar="N", help="at most N frames (after --stride)")
    parser.add_argument("--moving-threshold", type=float, help="the moving mask's threshold, in its statistic's "
                        "unit (default: the run's calibrated one)")
    parser.add_argument("--alpha-s", type=float, default=0.01, help="moving-mask sharpness alpha_s (default 0.01)")
    parser.add_argument("--video", metavar="FILE.mp4", help="also write the summary pictures as a video")
    parser.add_argument("--fps", type=float, help="--video's frame rate (default: the input video's, else 10)")
    parser.add_argument("--ply", action="store_true", help="also write a coloured point cloud of every frame")
    parser.add_argument("--no-summary", action="store_true", help="no summary/*.png pictures")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def check_arguments(args: argparse.Namespace) -> torch.device:
    """ValueError naming the first unusable argument; returns the device."""
    if args.fov is not None and not 0 < args.fov < 180:
        raise ValueError(f"--fov-deg: must be in (0, 180) degrees, got {args.fov:g}")
    if args.stride < 1:
        raise ValueError(f"--stride: must be an integer >= 1, got {args.stride}")
    if args.max_frames is not None and args.max_frames < 1:
        raise ValueError(f"--max-frames: must be an integer >= 1, got {args.max_frames}")
    if not args.alpha_s >= 0:
        raise ValueError(f"--alpha-s: must be >= 0, got {args.alpha_s}")
    if args.fps is not None and not args.fps > 0:
        raise ValueError(f"--fps: must be > 0, got {args.fps:g}")
    if args.video and not args.video.lower().endswith(".mp4"):
        raise ValueError(f"--video {args.video}: expected a file name ending in .mp4")
    try:
        device = torch.device(args.device)
        torch.empty(0, device=device)
    except (RuntimeError, AssertionError) as error:
        raise ValueError(f"--device {args.device}: not usable ({str(error).splitlines()[0]})") from None
    return device


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        size = parse_size(args.size) if args.size else None
        K = parse_intrinsics(args.intrinsics) if args.intrinsics else None
        device = check_arguments(args)
    except ValueError as error:
        parser.error(str(error))
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        parser.error(f"--out {args.out}: exists and is not a folder")

    from .runs import Networks, read_saved_run   # imported here: --help stays fast
    try:
        run = read_saved_run(args.checkpoint)
        nets = Networks(run.modules(), size or (run.config.data.height, run.config.data.width), device)
    except (FileNotFoundError, ValueError) as error:
        parser.error(f"--checkpoint: {error}")
    rule, rule_source = choose_mask_rule(run, args.moving_threshold)

    try:   # a folder's frames and a video's first are decoded here: a bad input stops before anything is written
        source = FrameSource(args.input, args.stride, args.max_frames)
        source.check()
        frames = iter(source)
        first = next(frames)
    except InputError as error:
        parser.error(f"--input: {error}")
    except KeyboardInterrupt:
        print("\nepc.predict: interrupted (Ctrl-C) before the first frame; nothing written", file=sys.stderr)
        return 130

    H, W = first[2].shape[:2]
    if K is None and args.fov is not None:
        K, K_source = intrinsics_from_fov(W, H, args.fov), f"--fov-deg {args.fov:g}"
    elif K is None:
        K, K_source = run_intrinsics(run.config, W, H)
    else:
        K_source = "--intrinsics"
    fps = args.fps or (source.fps if source.kind == "video" and source.fps else 10.0)
    outputs = PredictOutputs(summary=not args.no_summary, video=args.video, fps=fps, ply=args.ply)
    depth_scale = rule.scale if run.mask_rule or run.config.data.stereo else None
    predictor = Predictor(nets, K, rule, args.alpha_s, args.out, outputs, depth_scale)
    try:
        n, poses = predictor.run(itertools.chain([first], frames), source.total, progress=not args.no_progress)
    except (InputError, OSError) as error:
        print(f"\nepc.predict: error: {error} (outputs of the frames before it are kept in {args.out})",
              file=sys.stderr)
        return 2
    predictor.write_meta({"checkpoint": os.path.abspath(run.path), "input": os.path.abspath(args.input),
                          "intrinsics_source": K_source, "moving_mask_source": rule_source})
    if source.shortfall:
        print(f"epc.predict: warning: {args.input}: the video's header promises {source.shortfall[0]} frames, "
              f"{source.shortfall[1]} decoded", file=sys.stderr)
    if predictor.interrupted:   # one line: where it stopped and what is kept
        where = f"after frame {predictor.stems[-1]} ({n} of {source.total or '?'})" if n else "during the first frame"
        kept = f" and trajectory.txt ({len(poses)} poses)" if poses is not None else ""
        print(f"epc.predict: interrupted (Ctrl-C) {where}; the outputs so far{kept} are in {args.out}", file=sys.stderr)
        return 130
    print_report(predictor, args.input, source.kind, args.video, rule_source, K_source)
    return 0


if __name__ == "__main__":
    sys.exit(main())
