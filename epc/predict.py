"""Prediction on your own images and videos: ``python -m epc.predict``.

    python -m epc.predict --checkpoint runs/default --input frame.png --out pred/      # depth only
    python -m epc.predict --checkpoint runs/default --input my_drive/ --out pred/      # folder of frames
    python -m epc.predict --checkpoint runs/default/checkpoint.pt --input drive.mp4 --out pred/ \\
        --fov 90 --size 128x416 --stride 2 --max-frames 500

--input is an image file, a folder of frames (png/jpg/jpeg/bmp, sorted by file name; other
files and sub-folders are ignored) or a video file (anything cv2.VideoCapture decodes).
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
    moving/t_mask.png     ||M_d|| > --moving-threshold, tinted red (default: the evaluation protocol's
                          threshold for the checkpoint's data, epc.metrics.SYNTHETIC_MOVING_THRESHOLD
                          for the synthetic world, KITTI_MOVING_THRESHOLD (the paper's 3) otherwise;
                          in the network's depth units)

and, for a sequence (2+ frames):

    trajectory.txt        camera-to-world poses, KITTI format (12 numbers a line, one line per
                          frame in order, the first frame the identity), in the network's depth scale
    trajectory.png        top view (x-z plane, x right, z forward up the picture) of the path

The chain is P_0 = I, P_{t+1} = P_t @ inv(T_{t->t+1}), with T_{t->t+1} the "next" pose of
MotionNet on the triplet (t-1, t, t+1). The first frame has no previous frame: the nearest
frame, frame 0 itself, stands in for it (as epc.data.other.Sintel does), so a 2-frame input
uses the triplet (0, 0, 1). The last frame needs no triplet of its own (it only receives a pose).

Intrinsics (at the input size): --intrinsics fx,fy,cx,cy, else a pinhole with horizontal field
of view --fov (default epc.data.other.DEFAULT_FOV_DEG = 75 degrees), scaled to the network size.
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

from .data.other import DEFAULT_FOV_DEG
from .metrics import KITTI_MOVING_THRESHOLD, SYNTHETIC_MOVING_THRESHOLD
from .prediction import FrameSource, InputError, Predictor, parse_intrinsics
from .runs import parse_size


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m epc.predict", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="run directory of epc.train or its checkpoint.pt")
    parser.add_argument("--input", required=True, help="image file, folder of frames, or video file")
    parser.add_argument("--out", required=True, help="output folder (created; existing files are overwritten)")
    k = parser.add_mutually_exclusive_group()
    k.add_argument("--fov", type=float, help=f"horizontal field of view in degrees (default {DEFAULT_FOV_DEG:g})")
    k.add_argument("--intrinsics", metavar="FX,FY,CX,CY", help="pinhole intrinsics in pixels of the input size")
    parser.add_argument("--size", metavar="HxW", help="network input size (default: the checkpoint's data size)")
    parser.add_argument("--stride", type=int, default=1, metavar="K", help="every K-th frame of a video or folder "
                        "(default 1: every frame)")
    parser.add_argument("--max-frames", type=int, metavar="N", help="at most N frames (after --stride)")
    parser.add_argument("--moving-threshold", type=float,
                        help="the HMP's ||M_d|| above which a pixel is moving in moving/*_mask.png (default: the "
                             f"evaluation protocol's, {SYNTHETIC_MOVING_THRESHOLD:g} for a synthetic-world run, "
                             f"{KITTI_MOVING_THRESHOLD:g} otherwise)")
    parser.add_argument("--alpha-s", type=float, default=0.01, help="moving-mask sharpness alpha_s (default 0.01)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)

    try:
        size = parse_size(args.size) if args.size else None
        K = parse_intrinsics(args.intrinsics) if args.intrinsics else None
        fov = DEFAULT_FOV_DEG if args.fov is None else args.fov
        if not 0 < fov < 180:
            raise ValueError(f"--fov: must be in (0, 180) degrees, got {fov:g}")
        if args.stride < 1:
            raise ValueError(f"--stride: must be an integer >= 1, got {args.stride}")
        if args.max_frames is not None and args.max_frames < 1:
            raise ValueError(f"--max-frames: must be an integer >= 1, got {args.max_frames}")
        if not args.alpha_s >= 0:
            raise ValueError(f"--alpha-s: must be >= 0, got {args.alpha_s}")
        try:
            device = torch.device(args.device)
            torch.empty(0, device=device)
        except (RuntimeError, AssertionError) as error:
            raise ValueError(f"--device {args.device}: not usable ({str(error).splitlines()[0]})") from None
    except ValueError as error:
        parser.error(str(error))
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        parser.error(f"--out {args.out}: exists and is not a folder")

    from .runs import load_run   # imported here: --help stays fast
    try:
        config, nets = load_run(args.checkpoint)
    except (FileNotFoundError, ValueError) as error:
        parser.error(f"--checkpoint: {error}")
    net_size = size or (config.data.height, config.data.width)
    if args.moving_threshold is None:
        args.moving_threshold = SYNTHETIC_MOVING_THRESHOLD if config.data.source == "synthetic" else KITTI_MOVING_THRESHOLD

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

    predictor = Predictor(nets, net_size, device, K, fov, args.alpha_s, args.moving_threshold, args.out)
    try:
        n, poses = predictor.run(itertools.chain([first], frames), source.total, progress=not args.no_progress)
    except InputError as error:
        print(f"\nepc.predict: error: {error} (outputs of the frames before it are kept in {args.out})",
              file=sys.stderr)
        return 2
    if source.shortfall:
        print(f"epc.predict: warning: {args.input}: the video's header promises {source.shortfall[0]} frames, "
              f"{source.shortfall[1]} decoded", file=sys.stderr)
    if predictor.interrupted:   # one line: where it stopped and what is kept
        where = f"after frame {predictor.stems[-1]} ({n} of {source.total or '?'})" if n else "during the first frame"
        kept = f" and trajectory.txt ({len(poses)} poses)" if poses is not None else ""
        print(f"epc.predict: interrupted (Ctrl-C) {where}; the outputs so far{kept} are in {args.out}", file=sys.stderr)
        return 130

    c = predictor.counts
    H, W = predictor.input_size
    print(f"epc.predict: {n} frame(s) of {W}x{H} from {args.input} ({source.kind}), "
          f"network size {net_size[0]}x{net_size[1]}")
    print(f"  depth/       {c['depth']} colour-mapped depth PNG(s) + {c['depth']} float32 .npy")
    if n >= 2:
        print(f"  flow/        {c['flow']} flow(s) t->t+1: colour-wheel PNG, KITTI PNG (*_kitti.png), float32 .npy")
        print(f"  visibility/  {c['visibility']} overlay(s) of the occluded pixels (1 - V)")
        print(f"  moving/      {c['moving']} overlay(s) of S and {c['moving']} of ||M_d|| > {args.moving_threshold:g} "
              f"(*_mask.png)")
        print(f"  trajectory.txt ({len(poses)} camera-to-world poses, KITTI format) and trajectory.png (top view)")
    else:
        print("  single image: depth only (flow, visibility, moving mask and trajectory need 2+ frames)")
    print(f"written to {os.path.abspath(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
