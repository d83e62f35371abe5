"""One's own footage: 3-frame snippets of a folder of frames or a video file, and the training
and held-out snippets of a video, a folder of videos or a folder of frame folders
(footage_snippets, data.source "video" and "frames").

Same sample layout, error and skip_bad rules as every loader (epc.data.base; epc.data.kitti's
module docstring has the details); K from the user, else from a horizontal field of view
(epc.data.base.DEFAULT_FOV_DEG).

Example::

    ds = FrameFolderSnippets("my_drive/", height=128, width=416)          # 75 degree FoV
    ds = VideoSnippets("drive.mp4", height=128, width=416, K=K_at_stored_size)
"""
import math
import os
import warnings
from collections.abc import Sequence

import cv2
import numpy as np
import torch

from . import io
from .base import FovDefaultIntrinsics, SnippetDataset, resize_image, scale_intrinsics_to_size, to_chw

__all__ = ["IMAGE_EXTENSIONS", "VIDEO_EXTENSIONS", "FrameFolderSnippets", "VideoSnippets", "footage_snippets"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv")


class FrameFolderSnippets(FovDefaultIntrinsics, SnippetDataset):
    """3-frame snippets of a folder of frames (sorted by file name; png/jpg/bmp/ppm/tif).

    K: (3, 3) at the stored image size, else the DEFAULT_FOV_DEG (75 degrees horizontal)
    default, or ``fov_deg``. The first and last frame are only used as neighbours.
    """

    def __init__(self, folder: str, height: int | None, width: int | None, K: np.ndarray | None = None,
                 fov_deg: float | None = None, skip_bad: bool = False, verify: bool = False) -> None:
        super().__init__(height, width, False, skip_bad, verify)
        self._init_intrinsics(K, fov_deg)
        if not os.path.isdir(folder):
            raise FileNotFoundError(f"{folder}: no such directory")
        files = sorted(os.path.join(folder, f) for f in os.listdir(folder)
                       if os.path.splitext(f)[1].lower() in IMAGE_EXTENSIONS)
        if len(files) < 3:
            raise FileNotFoundError(f"{folder}: {len(files)} image file(s), a snippet needs 3")
        self._finish((os.path.basename(files[i]),
                      {"target": files[i], "sources": [files[i - 1], files[i + 1]], "K": None})
                     for i in range(1, len(files) - 1))


class VideoSnippets(FovDefaultIntrinsics, torch.utils.data.Dataset):
    """3-frame snippets of a video file read with cv2.VideoCapture.

    All frames are decoded once when the dataset is built and kept, resized to
    (height, width), as uint8 in memory (about H * W * 3 bytes per frame); ``max_frames`` caps
    how many. K and fov_deg as in FrameFolderSnippets (K at the video's stored size). A file
    that cannot be opened, or holds fewer than 3 frames, raises an error naming it.
    """

    def __init__(self, path: str, height: int | None, width: int | None, K: np.ndarray | None = None,
                 fov_deg: float | None = None, max_frames: int | None = None) -> None:
        io._require_file(path)
        self._init_intrinsics(K, fov_deg)
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise io.DataFileError(path, "cv2.VideoCapture cannot open it as a video")
        frames, self.orig_size = [], None
        try:
            while max_frames is None or len(frames) < max_frames:
                ok, bgr = cap.read()
                if not ok:
                    break
                if self.orig_size is None:
                    self.orig_size = bgr.shape[:2]
                frames.append(resize_image(bgr[..., ::-1], height, width))
        finally:
            cap.release()
        if len(frames) < 3:
            raise io.DataFileError(path, f"decoded {len(frames)} frame(s), a snippet needs 3")
        self.frames = frames
        self.size = frames[0].shape[:2]
        K0 = self._default_K(self.orig_size, None)
        self.K = torch.from_numpy(scale_intrinsics_to_size(K0, self.orig_size, self.size)).float()

    def __len__(self) -> int:
        return len(self.frames) - 2

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self):
            raise IndexError(i)
        f = lambda j: to_chw(self.frames[j].astype(np.float32) / 255.0)  # noqa: E731
        return {"target": f(i + 1), "sources": torch.stack([f(i), f(i + 2)]), "K": self.K.clone(),
                "orig_size": torch.tensor(self.orig_size, dtype=torch.int64)}


def _footage_parts(root, source):
    """The videos (source "video") or frame folders (source "frames") under root, sorted by name."""
    has_images = lambda d: sum(os.path.splitext(f)[1].lower() in IMAGE_EXTENSIONS for f in os.listdir(d))  # noqa: E731
    if source == "video":
        if not os.path.isdir(root):
            return [root]
        parts = sorted(os.path.join(root, f) for f in os.listdir(root)
                       if os.path.splitext(f)[1].lower() in VIDEO_EXTENSIONS)
        what = f"no video files ({', '.join(VIDEO_EXTENSIONS)})"
    elif source == "frames":
        if not os.path.isdir(root):
            raise FileNotFoundError(f"{root}: no such directory")
        if has_images(root):
            return [root]
        parts = sorted(p for p in (os.path.join(root, f) for f in os.listdir(root))
                       if os.path.isdir(p) and has_images(p))
        what = "no image files and no sub-folders of image files"
    else:
        raise ValueError(f"source must be 'video' or 'frames', got {source!r}")
    if not parts:
        raise FileNotFoundError(f"{root}: {what}")
    return parts


def footage_snippets(root: str, source: str, height: int, width: int, intrinsics: Sequence[float] | None = None,
                     fov_deg: float | None = None, held_out_fraction: float = 0.0
                     ) -> tuple[torch.utils.data.Dataset, torch.utils.data.Dataset | None]:
    """(training snippets, held-out snippets or None) of one's own footage at (height, width).

    root: a video file or a folder of videos (source "video"), a folder of frames or a folder of
    frame folders (source "frames"). intrinsics: [fx, fy, cx, cy] at the stored size, else
    ``fov_deg`` (default DEFAULT_FOV_DEG). The last ``held_out_fraction`` of each video's frames
    (at least 3 where the fraction is > 0) make the held-out snippets; no training snippet uses
    any of them. Frames whose aspect ratio differs from width / height are resized with a warning
    (K is scaled per axis, so the geometry stays right, but the picture is stretched)."""
    K = None
    if intrinsics is not None:
        fx, fy, cx, cy = (float(v) for v in intrinsics)
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    train, held_out = [], []
    for part in _footage_parts(root, source):
        ds = (VideoSnippets(part, height, width, K=K, fov_deg=fov_deg) if source == "video" else
              FrameFolderSnippets(part, height, width, K=K, fov_deg=fov_deg))
        orig = tuple(int(v) for v in (ds.orig_size if source == "video" else ds[0]["orig_size"]))
        if abs(orig[1] / orig[0] - width / height) > 0.01 * width / height:
            warnings.warn(f"{part}: frames of {orig[1]}x{orig[0]} (aspect {orig[1] / orig[0]:.3f}) are resized to "
                          f"{width}x{height} (aspect {width / height:.3f}); set data.height / data.width to keep "
                          "the aspect ratio", stacklevel=2)
        frames = len(ds) + 2   # snippet i holds frames i, i + 1, i + 2
        kept = max(3, math.ceil(frames * held_out_fraction)) if held_out_fraction > 0 else 0
        if frames - kept < 3:
            raise io.DataFileError(part, f"{frames} frames cannot give {kept} held-out frames and 3 to train on "
                                         "(a longer video, or data.held_out_fraction = 0)")
        train.append(torch.utils.data.Subset(ds, range(frames - kept - 2)))
        if kept:
            held_out.append(torch.utils.data.Subset(ds, range(frames - kept, frames - 2)))
    concat = lambda parts: parts[0] if len(parts) == 1 else torch.utils.data.ConcatDataset(parts)  # noqa: E731
    return concat(train), (concat(held_out) if held_out else None)
