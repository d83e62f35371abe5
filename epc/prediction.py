"""Prediction on a sequence of frames: depth, flow, visibility, the moving-object mask and the
camera trajectory of every frame, written as pictures and arrays (``python -m epc.predict`` is the
command line; its help describes the outputs)."""
import math
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence

import cv2
import numpy as np
import torch
from torch import nn

from .data import io
from .data.base import resize_image
from .data.other import IMAGE_EXTENSIONS, intrinsics_from_fov
from .geometry import resize_flow, scale_intrinsics
from .hmp import parse_motion
from .progress import ProgressBar
from .runs import Networks, resize_map
from .visualize import colorize_depth, flow_to_color, overlay_mask


FRAME_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")


OCCLUDED_COLOUR = (40, 90, 255)


MOVING_COLOUR = (255, 40, 40)


class InputError(Exception):
    """An input that cannot be used; the message names the file."""


class FrameSource:
    """The frames of an image file, a folder of frames or a video, decoded one at a time as
    (name, stem, float32 (H, W, 3) RGB in [0, 1]): name says where the frame came from, for
    messages; stem names its outputs: the file name without extension for an image or a folder's
    frame, the zero-padded index in the video for a video frame (000000, 000002, ... with stride 2).

    stride: every stride-th frame (0, stride, 2 stride, ...); max_frames: at most that many of
    them. ``total`` is the count to run (a video's from the container's estimate, None if it has
    none); after a video is read, ``shortfall`` is (frames the header promised, frames decoded)
    when it decoded fewer, else None."""

    def __init__(self, path: str, stride: int = 1, max_frames: int | None = None) -> None:
        self.path, self.video, self.stride, self.max_frames = path, None, stride, max_frames
        self.shortfall = None
        if os.path.isdir(path):
            files = sorted(f for f in os.listdir(path) if os.path.splitext(f)[1].lower() in FRAME_EXTENSIONS
                           and os.path.isfile(os.path.join(path, f)))
            if not files:
                raise InputError(f"{path}: folder holds no frames (png/jpg/jpeg/bmp)")
            files = files[::stride][:max_frames]
            seen = {}
            for f in files:   # the outputs are named by the stem: two frames may not share one
                stem = os.path.splitext(f)[0]
                if stem in seen:
                    raise InputError(f"{os.path.join(path, f)}: has the name {stem!r} of {seen[stem]} too "
                                     "(the outputs are named by the file name without extension)")
                seen[stem] = f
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
            self.header_count = max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0) or None
            self.total = self.header_count and -(-self.header_count // stride)
            if self.total and max_frames:
                self.total = min(self.total, max_frames)

    def check(self) -> None:
        """Decodes every frame of a folder once, before any network runs: an unreadable frame or one
        of another size stops here, naming the file (a video is checked as it is read)."""
        if self.video is not None or len(self.files) < 2:
            return
        first = None
        for f in self.files:
            try:
                shape = io.read_image(f).shape[:2]
            except (FileNotFoundError, ValueError) as error:
                raise InputError(str(error)) from None
            if first is None:
                first = (f, shape)
            elif shape != first[1]:
                raise InputError(f"{f}: frame is {shape[1]}x{shape[0]} (WxH), the first frame ({first[0]}) "
                                 f"{first[1][1]}x{first[1][0]}; all frames must have one size")

    def __iter__(self) -> Iterator[tuple[str, str, np.ndarray]]:
        if self.video is None:
            for f in self.files:
                try:
                    yield f, os.path.splitext(os.path.basename(f))[0], io.read_image(f)
                except (FileNotFoundError, ValueError) as error:
                    raise InputError(str(error)) from None
            return
        index = kept = 0   # frames of the video seen, frames given out
        try:
            while self.max_frames is None or kept < self.max_frames:
                if index % self.stride:   # skipped frames are only grabbed, not decoded
                    if not self.video.grab():
                        break
                    index += 1
                    continue
                ok, bgr = self.video.read()
                if not ok:
                    break
                index, kept = index + 1, kept + 1
                rgb = np.ascontiguousarray(bgr[..., ::-1])
                scale = 65535.0 if rgb.dtype == np.uint16 else 255.0
                yield f"{self.path} frame {index - 1}", f"{index - 1:06d}", rgb.astype(np.float32) / np.float32(scale)
            else:
                index = None   # stopped at max_frames: the rest was not read
        finally:
            self.video.release()
        if index == 0:
            raise InputError(f"{self.path}: cv2.VideoCapture opened it but decoded no frame")
        if index is not None and self.header_count and index < self.header_count:
            self.shortfall = (self.header_count, index)


def parse_intrinsics(text: str) -> np.ndarray:
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--intrinsics: expected fx,fy,cx,cy (pixels of the input), got {text!r}") from None
    if not (fx > 0 and fy > 0 and all(map(math.isfinite, (fx, fy, cx, cy)))):
        raise ValueError(f"--intrinsics: fx and fy must be positive and all values finite, got {text!r}")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)


def write_rgb(path: str, rgb: np.ndarray) -> None:
    if not cv2.imwrite(path, np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"{path}: cv2.imwrite failed")


def draw_trajectory(poses: np.ndarray, path: str, size: int = 512, margin: int = 40) -> None:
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


class Predictor:
    """Runs the networks frame by frame over a sliding window of three frames, so memory does
    not grow with the length of a video."""

    def __init__(self, nets: Mapping[str, nn.Module], net_size: Sequence[int], device: str | torch.device,
                 K_input: np.ndarray | None, fov: float, alpha_s: float, moving_threshold: float,
                 out_dir: str) -> None:
        self.nets = Networks(nets, net_size, device)   # the same network runner as epc.eval --checkpoint
        self.net_size, self.device = net_size, device
        self.K_input, self.fov = K_input, fov
        self.alpha_s, self.threshold, self.out = alpha_s, moving_threshold, out_dir
        self.input_size = self.K_net = None
        self.counts = {"depth": 0, "flow": 0, "visibility": 0, "moving": 0}
        self.steps = []   # T_{t -> t+1}, (4, 4) float64

    def tensor(self, rgb: np.ndarray, name: str) -> torch.Tensor:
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

    def write_depth(self, name: str, depth: torch.Tensor) -> None:
        full = resize_map(depth, self.input_size).astype(np.float32)
        np.save(os.path.join(self.out, "depth", f"{name}.npy"), full)
        write_rgb(os.path.join(self.out, "depth", f"{name}.png"), colorize_depth(full))
        self.counts["depth"] += 1

    def pair(self, name: str, x_prev: torch.Tensor, x_t: torch.Tensor, x_next: torch.Tensor, depth_t: torch.Tensor,
             depth_next: torch.Tensor, rgb: np.ndarray) -> None:
        """Flow t -> t+1, the pose T_{t->t+1} and the HMP of frame t against t+1."""
        flow_ts, flow_st = self.nets.flows(x_t, x_next)
        T = self.nets.poses(x_t, x_prev, x_next)[:, 1]
        self.steps.append(T[0].numpy())
        parsed = parse_motion(depth_t, depth_next, flow_ts, flow_st, self.K_net, T.float(), self.alpha_s)
        H, W = self.input_size
        flow = resize_flow(flow_ts, (H, W))[0].permute(1, 2, 0).numpy().astype(np.float32)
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
    def run(self, frames: Iterable[tuple[str, str, np.ndarray]], total: int | None = None,
            progress: bool = True) -> tuple[int, np.ndarray | None]:
        """frames: iterable of (name, stem, float32 (H, W, 3) RGB); returns (frame count, poses or None).
        Ctrl-C (KeyboardInterrupt) stops after what is written (``interrupted`` is then True): the
        trajectory of the frames done is still written."""
        os.makedirs(os.path.join(self.out, "depth"), exist_ok=True)
        bar = ProgressBar("epc.predict", total, "frames", progress and (total or 2) > 1)
        prev = cur = None   # (stem, rgb, network input, depth)
        self.stems, self.interrupted = [], False
        try:
            for name, stem, rgb in frames:
                x = self.tensor(rgb, name)
                frame = (stem, rgb, x, self.nets.depth(x))
                self.write_depth(stem, frame[3])
                self.stems.append(stem)
                if cur is not None:
                    if len(self.stems) == 2:
                        for d in ("flow", "visibility", "moving"):
                            os.makedirs(os.path.join(self.out, d), exist_ok=True)
                    x_prev = prev[2] if prev is not None else cur[2]   # frame 0: itself as its previous
                    self.pair(cur[0], x_prev, cur[2], x, cur[3], frame[3], cur[1])
                prev, cur = cur, frame
                bar.update(len(self.stems))
        except KeyboardInterrupt:
            self.interrupted = True
        finally:
            bar.close()
        n, poses = len(self.stems), None
        if self.steps:   # one pose per frame whose step to the next is done, and the last one's
            chain = [np.eye(4)]
            for T in self.steps:
                chain.append(chain[-1] @ np.linalg.inv(T))
            poses = np.stack(chain)
            io.write_kitti_poses(os.path.join(self.out, "trajectory.txt"), poses)
            draw_trajectory(poses, os.path.join(self.out, "trajectory.png"))
        return n, poses
