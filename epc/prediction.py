"""Prediction on a sequence of frames: depth, flow, visibility, the moving-object mask and the
camera trajectory of every frame, written as pictures and arrays (``python -m epc.predict`` is the
command line; its help describes the outputs)."""
import json
import math
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from . import config as cfg
from .data import io, synthetic
from .data.base import DEFAULT_FOV_DEG, intrinsics_from_fov, resize_image, to_chw
from .data.footage import IMAGE_EXTENSIONS
from .geometry import chain_poses, resize_flow, scale_intrinsics
from .hmp import MovingMaskRule, parse_motion
from .metrics import KITTI_MOVING_THRESHOLD, SEGMENTATION_STATISTICS
from .progress import ProgressBar
from .runs import Networks, SavedRun, resize_map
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
        self.shortfall = self.fps = None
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
            self.fps = float(cap.get(cv2.CAP_PROP_FPS)) / stride or None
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


def run_intrinsics(config: cfg.TrainConfig, width: int, height: int) -> tuple[np.ndarray, str]:
    """(K (3, 3) float64 at an input of width x height, where it comes from) by the run's data
    configuration: data.intrinsics, else data.fov_deg, else the KITTI-like camera of the synthetic
    world and of KITTI (fx = 0.58 W, fy = 1.92 H, centred), else DEFAULT_FOV_DEG."""
    d = config.data
    if d.intrinsics is not None:
        fx, fy, cx, cy = d.intrinsics
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64), "the run's data.intrinsics"
    if d.fov_deg is not None:
        return intrinsics_from_fov(width, height, d.fov_deg), f"the run's data.fov_deg ({d.fov_deg:g} degrees)"
    if d.source in ("synthetic", "kitti"):
        return synthetic.intrinsics(height, width).double().numpy(), "the KITTI-like camera of the run's data"
    return intrinsics_from_fov(width, height, DEFAULT_FOV_DEG), f"a {DEFAULT_FOV_DEG:g}-degree field of view"


def fallback_mask_rule(config: cfg.TrainConfig) -> tuple[MovingMaskRule, str]:
    """The mask of a run without a calibrated rule (no validation worlds: KITTI, own footage; or a
    checkpoint inside a stage): the paper's ||M_d|| > 3, in metres for stereo-trained depth, in the
    network's depth units otherwise (an unknown scale: set --moving-threshold)."""
    rule = MovingMaskRule("motion", KITTI_MOVING_THRESHOLD, 1.0)
    if config.data.stereo:
        return rule, "the paper's threshold (metric depth of a stereo run; not calibrated)"
    return rule, "the paper's threshold in the network's depth units (mono run, not calibrated: set --moving-threshold)"


def choose_mask_rule(run: SavedRun, threshold: float | None = None) -> tuple[MovingMaskRule, str]:
    """(the moving mask's rule, where it comes from): the run's calibrated rule, else
    fallback_mask_rule; a given threshold replaces the rule's (in its statistic's unit)."""
    rule, source = (run.mask_rule, "calibrated on the run's validation worlds") if run.mask_rule else \
        fallback_mask_rule(run.config)
    if threshold is not None:
        rule, source = MovingMaskRule(rule.statistic, threshold, rule.scale), "--moving-threshold"
    return rule, source


@dataclass
class PredictOutputs:
    """What epc.predict writes beside the per-task files: summary pictures, a video of them (path,
    frames per second) and point clouds."""

    summary: bool = True
    video: str | None = None
    fps: float = 10.0
    ply: bool = False


SUMMARY_PANEL_WIDTH = 480   # px: wider inputs are shown smaller in the summary pictures


class Predictor:
    """Runs the networks frame by frame over a sliding window of three frames, so memory does
    not grow with the length of a video. The pose of frame t against t+1 comes from MotionNet on
    (t, t-1, t+1); the first frame's from the triplet (1, 0, 2), as inv(T_{1->0}), as the
    evaluation chains it (Networks.trajectory); a 2-frame input uses the triplet (0, 0, 1)."""

    def __init__(self, nets: Networks, K_input: np.ndarray | None, mask_rule: MovingMaskRule, alpha_s: float,
                 out_dir: str, outputs: PredictOutputs | None = None, depth_scale: float | None = None) -> None:
        self.nets, self.net_size = nets, nets.size
        self.K_input, self.rule, self.alpha_s, self.out = K_input, mask_rule, alpha_s, out_dir
        self.outputs, self.depth_scale = outputs or PredictOutputs(), depth_scale
        self.input_size = self.K_net = None
        self.depth_top = self.flow_top = None   # colour scales, fixed by the first frame / pair
        self.video = None
        self.counts = {"depth": 0, "flow": 0, "visibility": 0, "moving": 0, "summary": 0, "ply": 0, "video": 0}
        self.steps = []   # T_{t -> t+1}, (4, 4) float64

    def tensor(self, rgb: np.ndarray, name: str) -> torch.Tensor:
        if self.input_size is None:
            self.input_size = rgb.shape[:2]
            H, W = self.input_size
            K = self.K_input if self.K_input is not None else intrinsics_from_fov(W, H, DEFAULT_FOV_DEG)
            self.K_input = K
            h, w = self.net_size
            self.K_net = scale_intrinsics(torch.from_numpy(K).float()[None], w / W, h / H)
        elif rgb.shape[:2] != self.input_size:
            raise InputError(f"{name}: frame is {rgb.shape[1]}x{rgb.shape[0]} (WxH), the first frame "
                             f"{self.input_size[1]}x{self.input_size[0]}; all frames must have one size")
        return to_chw(resize_image(rgb, *self.net_size))[None].to(self.nets.device)

    def path(self, folder: str, name: str) -> str:
        os.makedirs(os.path.join(self.out, folder), exist_ok=True)
        return os.path.join(self.out, folder, name)

    def write_depth(self, name: str, rgb: np.ndarray, depth: torch.Tensor) -> np.ndarray:
        """Writes depth/<name>.npy and .png (and ply/<name>.ply); returns the depth at the input size."""
        full = resize_map(depth, self.input_size).astype(np.float32)
        if self.depth_top is None:
            self.depth_top = float(np.percentile(1.0 / np.maximum(full, 1e-6), 95))
        np.save(self.path("depth", f"{name}.npy"), full)
        write_rgb(self.path("depth", f"{name}.png"), colorize_depth(full, 1.0 / self.depth_top))
        self.counts["depth"] += 1
        if self.outputs.ply:
            write_point_cloud(self.path("ply", f"{name}.ply"), full * (self.depth_scale or 1.0), self.K_input, rgb)
            self.counts["ply"] += 1
        return full

    def pair(self, name: str, x_t: torch.Tensor, x_next: torch.Tensor, depth_t: torch.Tensor,
             depth_next: torch.Tensor, rgb: np.ndarray, depth_full: np.ndarray, T: torch.Tensor) -> None:
        """Flow t -> t+1 and the HMP of frame t against t+1, T = T_{t->t+1} (1, 4, 4) float64."""
        flow_ts, flow_st = self.nets.flows(x_t, x_next)
        self.steps.append(T[0].numpy())
        parsed = parse_motion(depth_t, depth_next, flow_ts, flow_st, self.K_net, T.float(), self.alpha_s)
        moving = self.rule.mask(depth_t, depth_next, flow_ts, flow_st, self.K_net, T.float())[0, 0].numpy()
        H, W = self.input_size
        flow = resize_flow(flow_ts, (H, W))[0].permute(1, 2, 0).numpy().astype(np.float32)
        if self.flow_top is None:
            self.flow_top = max(float(np.percentile(np.linalg.norm(flow, axis=2), 99)), 1.0)
        np.save(self.path("flow", name + ".npy"), flow)
        flow_png = flow_to_color(flow, self.flow_top)
        write_rgb(self.path("flow", name + ".png"), flow_png)
        io.write_kitti_flow_png(self.path("flow", name + "_kitti.png"), flow)
        image = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
        occluded = overlay_mask(image, 1 - np.clip(resize_map(parsed.visibility, (H, W)), 0, 1), OCCLUDED_COLOUR, 0.6)
        write_rgb(self.path("visibility", name + ".png"), occluded)
        S = resize_map(parsed.moving_mask, (H, W))
        write_rgb(self.path("moving", name + ".png"), overlay_mask(image, S, MOVING_COLOUR, alpha=0.6))
        mask = cv2.resize(moving.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
        np.save(self.path("moving", name + "_mask.npy"), mask)
        marked = overlay_mask(image, mask.astype(np.float64), MOVING_COLOUR, alpha=0.6)
        write_rgb(self.path("moving", name + "_mask.png"), marked)
        for key in ("flow", "visibility", "moving"):
            self.counts[key] += 1
        if self.outputs.summary or self.outputs.video:
            depth_png = colorize_depth(depth_full, 1.0 / self.depth_top)
            self.summary(name, [(image, "image"), (depth_png, "depth"), (flow_png, "flow"),
                                (occluded, "occluded (1 - V)"), (marked, "moving")])

    def summary(self, name: str, panels: Sequence[tuple[np.ndarray, str]]) -> None:
        """summary/<name>.png: the panels side by side, each labelled; also the video's next frame."""
        picture = summary_picture(panels)
        if self.outputs.summary:
            write_rgb(self.path("summary", name + ".png"), picture)
            self.counts["summary"] += 1
        if self.outputs.video:
            if self.video is None:
                self.video = open_video(self.outputs.video, self.outputs.fps, picture.shape[:2])
            self.video.write(np.ascontiguousarray(picture[..., ::-1]))
            self.counts["video"] += 1

    @torch.no_grad()
    def run(self, frames: Iterable[tuple[str, str, np.ndarray]], total: int | None = None,
            progress: bool = True) -> tuple[int, np.ndarray | None]:
        """frames: iterable of (name, stem, float32 (H, W, 3) RGB); returns (frame count, poses or None).
        Ctrl-C (KeyboardInterrupt) stops after what is written (``interrupted`` is then True): the
        trajectory of the frames done is still written."""
        os.makedirs(self.out, exist_ok=True)
        bar = ProgressBar("epc.predict", total, "frames", progress and (total or 2) > 1)
        window = []   # the last three frames: (stem, rgb, network input, depth, depth at the input size)
        self.stems, self.interrupted = [], False
        try:
            for name, stem, rgb in frames:
                x = self.tensor(rgb, name)
                depth = self.nets.depth(x)
                window = (window + [(stem, rgb, x, depth, self.write_depth(stem, rgb, depth))])[-3:]
                self.stems.append(stem)
                self.pairs_of(window, len(self.stems))
                bar.update(len(self.stems))
            if len(self.stems) == 2:   # no third frame: frame 0 stands in for its own previous one
                self.pair_of(window[0], window[1], self.nets.poses(window[0][2], window[0][2], window[1][2])[:, 1])
        except KeyboardInterrupt:
            self.interrupted = True
        finally:
            bar.close()
            if self.video is not None:
                self.video.release()
        poses = None
        if self.steps:   # one pose per frame whose step to the next is done, and the last one's
            poses = chain_poses(self.steps)
            io.write_kitti_poses(os.path.join(self.out, "trajectory.txt"), poses)
            draw_trajectory(poses, os.path.join(self.out, "trajectory.png"))
        return len(self.stems), poses

    def pairs_of(self, window: Sequence[tuple], count: int) -> None:
        """The pairs that the frame just read completes: at the third frame the first two frames'
        (one MotionNet call on (1, 0, 2)), then each new frame's predecessor's."""
        if count < 3:
            return
        prev, cur, nxt = window
        T = self.nets.poses(cur[2], prev[2], nxt[2])
        if count == 3:
            self.pair_of(prev, cur, torch.linalg.inv(T[:, 0]))
        self.pair_of(cur, nxt, T[:, 1])

    def pair_of(self, frame: tuple, nxt: tuple, T: torch.Tensor) -> None:
        stem, rgb, x, depth, depth_full = frame
        self.pair(stem, x, nxt[2], depth, nxt[3], rgb, depth_full, T)

    def write_meta(self, more: dict[str, Any]) -> None:
        """meta.json: meta() and the caller's entries (where the checkpoint, intrinsics and rule come from)."""
        with open(os.path.join(self.out, "meta.json"), "w") as f:
            json.dump({**self.meta(), **more}, f, indent=2)

    def meta(self) -> dict[str, Any]:
        """What a user needs to read the outputs (sizes, intrinsics, the mask's rule, the depth's scale)."""
        rule = self.rule
        return {"input_size": list(self.input_size or ()), "network_size": list(self.net_size),
                "intrinsics": np.asarray(self.K_input).tolist() if self.K_input is not None else None,
                "depth_scale": self.depth_scale,
                "depth_unit": "metres after multiplying by depth_scale" if self.depth_scale else "the network's units",
                "moving_mask": {"statistic": rule.statistic, "meaning": SEGMENTATION_STATISTICS[rule.statistic],
                                "threshold": rule.threshold, "scale": rule.scale},
                "frames": list(getattr(self, "stems", [])), "counts": dict(self.counts)}


def print_report(predictor: Predictor, input_path: str, kind: str, video: str | None, rule_source: str,
                 K_source: str) -> None:
    """epc.predict's closing lines: what was written where, the mask's rule and the intrinsics."""
    c, rule, n = predictor.counts, predictor.rule, len(predictor.stems)
    H, W = predictor.input_size
    h, w = predictor.net_size
    print(f"epc.predict: {n} frame(s) of {W}x{H} from {input_path} ({kind}), network size {h}x{w}")
    print(f"  intrinsics   fx {predictor.K_input[0][0]:.1f}, fy {predictor.K_input[1][1]:.1f} ({K_source})")
    print(f"  depth/       {c['depth']} colour-mapped depth PNG(s) + {c['depth']} float32 .npy"
          + (f"; ply/ {c['ply']} point cloud(s)" if c["ply"] else ""))
    if n >= 2:
        print(f"  flow/        {c['flow']} flow(s) t->t+1: colour-wheel PNG, KITTI PNG (*_kitti.png), float32 .npy")
        print(f"  visibility/  {c['visibility']} overlay(s) of the occluded pixels (1 - V)")
        print(f"  moving/      {c['moving']} overlay(s) of S and {c['moving']} binary masks (*_mask.png, *_mask.npy): "
              f"{SEGMENTATION_STATISTICS[rule.statistic]} > {rule.threshold:.4g}, depth x {rule.scale:.4g} "
              f"({rule_source})")
        if c["summary"]:
            print(f"  summary/     {c['summary']} picture(s): image, depth, flow, occlusion, moving mask")
        if c["video"]:
            print(f"  {video}: {c['video']} frame(s) at {predictor.outputs.fps:g} fps")
        print(f"  trajectory.txt ({len(predictor.steps) + 1} camera-to-world poses, KITTI format) and trajectory.png")
    else:
        print("  single image: depth only (flow, visibility, moving mask and trajectory need 2+ frames)")
    print("  meta.json    sizes, intrinsics, depth scale, the moving mask's rule")
    print(f"written to {os.path.abspath(predictor.out)}")


def summary_picture(panels: Sequence[tuple[np.ndarray, str]]) -> np.ndarray:
    """(H', sum of widths, 3) uint8: RGB panels of one size side by side, each at most
    SUMMARY_PANEL_WIDTH wide, a label in its top-left corner."""
    h, w = panels[0][0].shape[:2]
    if w > SUMMARY_PANEL_WIDTH:
        h, w = max(1, round(h * SUMMARY_PANEL_WIDTH / w)), SUMMARY_PANEL_WIDTH
    out = []
    for image, label in panels:
        panel = np.ascontiguousarray(cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
                                     if image.shape[:2] != (h, w) else image.copy())
        cv2.putText(panel, label, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
        out.append(panel)
    return np.concatenate(out, axis=1)


def open_video(path: str, fps: float, size: Sequence[int]) -> cv2.VideoWriter:
    """An MPEG-4 (mp4v) writer of frames of size (H, W); OSError naming the file if it cannot open."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (int(size[1]), int(size[0])))
    if not writer.isOpened():
        raise OSError(f"{path}: cv2.VideoWriter cannot write an mp4v video there")
    return writer


def write_point_cloud(path: str, depth: np.ndarray, K: np.ndarray, rgb: np.ndarray) -> None:
    """Binary little-endian PLY of every pixel's camera point D(p) K^-1 (u, v, 1) (x right, y down,
    z forward, the depth's units) with the pixel's colour."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    K_inv = np.linalg.inv(np.asarray(K, np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ K_inv.T
    points = (rays * depth[..., None]).reshape(-1, 3)
    vertex = np.empty(H * W, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                    ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for k, axis in enumerate("xyz"):
        vertex[axis] = points[:, k]
    colour = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8).reshape(-1, 3)
    for k, channel in enumerate(("red", "green", "blue")):
        vertex[channel] = colour[:, k]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {H * W}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertex.tobytes())
