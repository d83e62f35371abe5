"""Prediction on your own images and videos: ``python -m epc.predict``.

    python -m epc.predict --checkpoint runs/default --input frame.png --out pred/      # depth only
    python -m epc.predict --checkpoint runs/default --input my_drive/ --out pred/      # folder of frames
    python -m epc.predict --checkpoint runs/default/checkpoint.pt --input drive.mp4 --out pred/ \\
        --fov 90 --size 128x416

--input is an image file, a folder of frames (png/jpg/jpeg/bmp, sorted by file name; other
files and sub-folders are ignored) or a video file (anything cv2.VideoCapture decodes). Every
frame is resized to the network size (the checkpoint's data.height x data.width, or --size HxW,
multiples of 8) and the results are resized back to the input size (flow vectors rescaled).
All frames of a folder must have the same size.

Written to --out, per frame t (zero-padded, 000000, 000001, ...):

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
                          threshold for the checkpoint's data, epc.evaluate.SYNTHETIC_MOVING_THRESHOLD
                          for the synthetic world, KITTI_MOVING_THRESHOLD (the paper's 3) otherwise;
                          in the network's depth units)

and, for a sequence (2+ frames):

    trajectory.txt        camera-to-world poses, KITTI format (12 numbers a line, one line per
                          frame, the first frame the identity), in the network's depth scale
    trajectory.png        top view (x-z plane, x right, z forward up the picture) of the path

The chain is P_0 = I, P_{t+1} = P_t @ inv(T_{t->t+1}), with T_{t->t+1} the "next" pose of
MotionNet on the triplet (t-1, t, t+1). The first frame has no previous frame: the nearest
frame, frame 0 itself, stands in for it (as epc.data.other.Sintel does), so a 2-frame input
uses the triplet (0, 0, 1). The last frame needs no triplet of its own (it only receives a pose).

Intrinsics (at the input size): --intrinsics fx,fy,cx,cy, else a pinhole with horizontal field
of view --fov (default epc.data.other.DEFAULT_FOV_DEG = 75 degrees), scaled to the network size.
A single image gives depth only. Runs on the CPU unless --device says otherwise, without
gradient; a progress bar goes to stderr (--no-progress turns it off). Bad arguments, an
unreadable input or checkpoint exit with code 2 and a message naming the problem.
"""
import argparse
import itertools
import math
import os
import sys
import time

import cv2
import numpy as np
import torch

from .data import io
from .data.base import resize_image
from .data.other import DEFAULT_FOV_DEG, IMAGE_EXTENSIONS, intrinsics_from_fov
from .evaluate import KITTI_MOVING_THRESHOLD, SYNTHETIC_MOVING_THRESHOLD
from .geometry import scale_intrinsics
from .hmp import parse_motion
from .inference import Networks, resize_map
from .models import INPUT_MULTIPLE, upsample_flow
from .visualize import colorize_depth, flow_to_color, overlay_mask

FRAME_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")
MIN_SIZE = 32   # as epc.config.validate: four output scales of a 7-level DispNet
OCCLUDED_COLOUR = (40, 90, 255)
MOVING_COLOUR = (255, 40, 40)


class InputError(Exception):
    """An input that cannot be used; the message names the file."""


# ----------------------------------------------------------------------------- inputs

class FrameSource:
    """The frames of an image file, a folder of frames or a video, decoded one at a time as
    float32 (H, W, 3) RGB in [0, 1]. ``total`` is the frame count (a video's is the container's
    estimate); ``names`` what each frame came from, for messages."""

    def __init__(self, path):
        self.path, self.video = path, None
        if os.path.isdir(path):
            files = sorted(f for f in os.listdir(path) if os.path.splitext(f)[1].lower() in FRAME_EXTENSIONS
                           and os.path.isfile(os.path.join(path, f)))
            if not files:
                raise InputError(f"{path}: folder holds no frames (png/jpg/jpeg/bmp)")
            self.files = [os.path.join(path, f) for f in files]
            self.kind, self.total = "folder", len(self.files)
        elif not os.path.exists(path):
            raise InputError(f"{path}: no such file or folder")
        elif os.path.splitext(path)[1].lower() in IMAGE_EXTENSIONS:
            self.files, self.kind, self.total = [path], "image", 1
        else:
            cap = cv2.VideoCapture(str(path))
            if not cap.isOpened():
                cap.release()
                raise InputError(f"{path}: cannot be read as an image or opened as a video (cv2.VideoCapture)")
            self.video, self.kind = cap, "video"
            self.total = max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0) or None

    def __iter__(self):
        if self.video is None:
            for f in self.files:
                try:
                    yield f, io.read_image(f)
                except (FileNotFoundError, ValueError) as error:
                    raise InputError(str(error)) from None
            return
        n = 0
        try:
            while True:
                ok, bgr = self.video.read()
                if not ok:
                    break
                n += 1
                rgb = np.ascontiguousarray(bgr[..., ::-1])
                scale = 65535.0 if rgb.dtype == np.uint16 else 255.0
                yield f"{self.path} frame {n - 1}", rgb.astype(np.float32) / np.float32(scale)
        finally:
            self.video.release()
        if n == 0:
            raise InputError(f"{self.path}: cv2.VideoCapture opened it but decoded no frame")


def parse_size(text):
    """'HxW' -> (H, W), both positive multiples of 8 and at least 32."""
    parts = text.lower().replace("*", "x").split("x")
    try:
        h, w = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"--size: expected HxW, e.g. 128x416, got {text!r}") from None
    if h % INPUT_MULTIPLE or w % INPUT_MULTIPLE or h < MIN_SIZE or w < MIN_SIZE:
        raise ValueError(f"--size: height and width must be multiples of {INPUT_MULTIPLE} and at least {MIN_SIZE}, "
                         f"got {h}x{w} (e.g. {max(MIN_SIZE, h // 8 * 8)}x{max(MIN_SIZE, w // 8 * 8)})")
    return h, w


def parse_intrinsics(text):
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--intrinsics: expected fx,fy,cx,cy (pixels of the input), got {text!r}") from None
    if not (fx > 0 and fy > 0 and all(map(math.isfinite, (fx, fy, cx, cy)))):
        raise ValueError(f"--intrinsics: fx and fy must be positive and all values finite, got {text!r}")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)


# ----------------------------------------------------------------------------- outputs

class Bar:
    """A tiny one-line progress bar on stderr (frames done / total, frames per second)."""

    def __init__(self, total, enabled):
        self.total, self.enabled = total, enabled
        self.start = self.last = time.perf_counter()
        self.shown = False

    def update(self, done, force=False):
        now = time.perf_counter()
        if not self.enabled or (now - self.last < 0.5 and not force):
            return
        self.last, self.shown = now, True
        rate = done / max(now - self.start, 1e-9)
        if self.total:
            frac = min(done / self.total, 1.0)
            bar = "#" * int(24 * frac) + "." * (24 - int(24 * frac))
            sys.stderr.write(f"\repc.predict [{bar}] {done}/{self.total} frames {rate:5.2f} fps   ")
        else:
            sys.stderr.write(f"\repc.predict {done} frames {rate:5.2f} fps   ")
        sys.stderr.flush()

    def close(self, done):
        if self.enabled and self.shown:
            self.update(done, force=True)
            sys.stderr.write("\n")
            sys.stderr.flush()


def write_rgb(path, rgb):
    if not cv2.imwrite(path, np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"{path}: cv2.imwrite failed")


def draw_trajectory(poses, path, size=512, margin=40):
    """Top view of camera-to-world poses (N, 4, 4): x to the right, z up the picture, equal
    scales; start in green, end in red; the label gives the extent in the network's depth units."""
    xz = poses[:, [0, 2], 3].astype(np.float64)
    lo, hi = xz.min(0), xz.max(0)
    extent = max(float((hi - lo).max()), 1e-6)
    scale = (size - 2 * margin) / extent
    centre = (lo + hi) / 2
    pts = np.stack([size / 2 + (xz[:, 0] - centre[0]) * scale,
                    size / 2 - (xz[:, 1] - centre[1]) * scale], 1)
    img = np.full((size, size, 3), 255, np.uint8)
    cv2.polylines(img, [np.round(pts).astype(np.int32).reshape(-1, 1, 2)], False, (200, 80, 0), 2, cv2.LINE_AA)
    for p in pts[1:-1]:
        cv2.circle(img, (int(round(p[0])), int(round(p[1]))), 2, (200, 80, 0), -1, cv2.LINE_AA)
    for p, colour in ((pts[0], (0, 170, 0)), (pts[-1], (0, 0, 220))):
        cv2.circle(img, (int(round(p[0])), int(round(p[1]))), 5, colour, -1, cv2.LINE_AA)
    cv2.putText(img, f"top view x-z, {len(poses)} poses, width {extent:.3g} units", (8, 18),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(img, "start", (8, 36), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 170, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "end", (60, 36), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 220), 1, cv2.LINE_AA)
    if not cv2.imwrite(path, img):
        raise OSError(f"{path}: cv2.imwrite failed")


# ----------------------------------------------------------------------------- the work

class Predictor:
    """Runs the networks frame by frame over a sliding window of three frames, so memory does
    not grow with the length of a video."""

    def __init__(self, nets, net_size, device, K_input, fov, alpha_s, moving_threshold, out_dir):
        self.nets = Networks(nets, net_size, device)   # the same network runner as epc.eval --checkpoint
        self.net_size, self.device = net_size, device
        self.K_input, self.fov = K_input, fov
        self.alpha_s, self.threshold, self.out = alpha_s, moving_threshold, out_dir
        self.input_size = self.K_net = None
        self.counts = {"depth": 0, "flow": 0, "visibility": 0, "moving": 0}
        self.steps = []   # T_{t -> t+1}, (4, 4) float64

    def tensor(self, rgb, name):
        if self.input_size is None:
            self.input_size = rgb.shape[:2]
            H, W = self.input_size
            K = self.K_input if self.K_input is not None else intrinsics_from_fov(W, H, self.fov)
            h, w = self.net_size
            self.K_net = scale_intrinsics(torch.from_numpy(K).float()[None], w / W, h / H)
        elif rgb.shape[:2] != self.input_size:
            raise InputError(f"{name}: frame is {rgb.shape[1]}x{rgb.shape[0]} (WxH), the first frame "
                             f"{self.input_size[1]}x{self.input_size[0]}; all frames must have one size")
        small = resize_image(rgb, *self.net_size)
        return torch.from_numpy(np.ascontiguousarray(small.transpose(2, 0, 1)))[None].to(self.device)

    def write_depth(self, t, depth):
        full = resize_map(depth, self.input_size).astype(np.float32)
        np.save(os.path.join(self.out, "depth", f"{t:06d}.npy"), full)
        write_rgb(os.path.join(self.out, "depth", f"{t:06d}.png"), colorize_depth(full))
        self.counts["depth"] += 1

    def pair(self, t, x_prev, x_t, x_next, depth_t, depth_next, rgb):
        """Flow t -> t+1, the pose T_{t->t+1} and the HMP of frame t against t+1."""
        flow_ts, flow_st = self.nets.flows(x_t, x_next)
        T = self.nets.poses(x_t, x_prev, x_next)[:, 1]
        self.steps.append(T[0].numpy())
        parsed = parse_motion(depth_t, depth_next, flow_ts, flow_st, self.K_net, T.float(), self.alpha_s)
        H, W = self.input_size
        name = f"{t:06d}"
        flow = upsample_flow(flow_ts, (H, W))[0].permute(1, 2, 0).numpy().astype(np.float32)
        np.save(os.path.join(self.out, "flow", name + ".npy"), flow)
        write_rgb(os.path.join(self.out, "flow", name + ".png"), flow_to_color(flow))
        io.write_kitti_flow_png(os.path.join(self.out, "flow", name + "_kitti.png"), flow)
        image = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
        V = resize_map(parsed.visibility, (H, W))
        S = resize_map(parsed.moving_mask, (H, W))
        moving = resize_map(parsed.moving(self.threshold), (H, W))
        write_rgb(os.path.join(self.out, "visibility", name + ".png"),
                  overlay_mask(image, 1 - np.clip(V, 0, 1), OCCLUDED_COLOUR, alpha=0.6))
        write_rgb(os.path.join(self.out, "moving", name + ".png"), overlay_mask(image, S, MOVING_COLOUR, alpha=0.6))
        write_rgb(os.path.join(self.out, "moving", name + "_mask.png"),
                  overlay_mask(image, (moving > 0.5).astype(np.float64), MOVING_COLOUR, alpha=0.6))
        for key in ("flow", "visibility", "moving"):
            self.counts[key] += 1

    @torch.no_grad()
    def run(self, frames, total=None, progress=True):
        """frames: iterable of (name, float32 (H, W, 3) RGB); returns (frame count, poses or None)."""
        os.makedirs(os.path.join(self.out, "depth"), exist_ok=True)
        bar = Bar(total, progress and (total or 2) > 1)
        prev = cur = None   # (index, rgb, network input, depth)
        n = 0
        for name, rgb in frames:
            x = self.tensor(rgb, name)
            frame = (n, rgb, x, self.nets.depth(x))
            self.write_depth(n, frame[3])
            if cur is not None:
                if n == 1:
                    for d in ("flow", "visibility", "moving"):
                        os.makedirs(os.path.join(self.out, d), exist_ok=True)
                x_prev = prev[2] if prev is not None else cur[2]   # frame 0: itself as its previous
                self.pair(cur[0], x_prev, cur[2], x, cur[3], frame[3], cur[1])
            prev, cur = cur, frame
            n += 1
            bar.update(n)
        bar.close(n)
        poses = None
        if n >= 2:
            chain = [np.eye(4)]
            for T in self.steps:
                chain.append(chain[-1] @ np.linalg.inv(T))
            poses = np.stack(chain)
            io.write_kitti_poses(os.path.join(self.out, "trajectory.txt"), poses)
            draw_trajectory(poses, os.path.join(self.out, "trajectory.png"))
        return n, poses


# ----------------------------------------------------------------------------- command line

def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m epc.predict", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="run directory of epc.train or its checkpoint.pt")
    parser.add_argument("--input", required=True, help="image file, folder of frames, or video file")
    parser.add_argument("--out", required=True, help="output folder (created; existing files are overwritten)")
    k = parser.add_mutually_exclusive_group()
    k.add_argument("--fov", type=float, help=f"horizontal field of view in degrees (default {DEFAULT_FOV_DEG:g})")
    k.add_argument("--intrinsics", metavar="FX,FY,CX,CY", help="pinhole intrinsics in pixels of the input size")
    parser.add_argument("--size", metavar="HxW", help="network input size (default: the checkpoint's data size)")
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

    from .train import load_run   # imported here: --help stays fast
    try:
        config, nets = load_run(args.checkpoint)
    except (FileNotFoundError, ValueError) as error:
        parser.error(f"--checkpoint: {error}")
    net_size = size or (config.data.height, config.data.width)
    if args.moving_threshold is None:
        args.moving_threshold = SYNTHETIC_MOVING_THRESHOLD if config.data.source == "synthetic" else KITTI_MOVING_THRESHOLD

    try:   # the first frame is decoded here, so an unreadable input stops before anything is written
        source = FrameSource(args.input)
        frames = iter(source)
        first = next(frames)
    except InputError as error:
        parser.error(f"--input: {error}")

    predictor = Predictor(nets, net_size, device, K, fov, args.alpha_s, args.moving_threshold, args.out)
    try:
        n, poses = predictor.run(itertools.chain([first], frames), source.total, progress=not args.no_progress)
    except InputError as error:
        print(f"\nepc.predict: error: {error} (outputs of the frames before it are kept in {args.out})",
              file=sys.stderr)
        return 2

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
