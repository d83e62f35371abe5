"""What every dataset loader shares: the SnippetDataset base class (entries of file paths ->
sample dicts) and the helpers that turn stored images and arrays into tensors.

Samples have the layout of the synthetic snippets dataset: "target" (3, H, W) float32 RGB in
[0, 1], "sources" (S, 3, H, W), "K" (3, 3) float32 scaled to the output size, with stereo
"target_right" (3, H, W) and "baseline", "orig_size" (2,) int64, and ground truth at the
original resolution under named keys (epc.data.kitti's module docstring has the details).
Missing files raise FileNotFoundError, corrupt ones epc.data.io.DataFileError; skip_bad=True
drops such samples when the dataset is built (counted in ``skipped``, reasons in
``skipped_reasons``) and warns.

Default intrinsics: where a dataset stores none and no K is given, K comes from a horizontal
field of view (DEFAULT_FOV_DEG = 75 degrees): fx = fy = W / (2 tan(fov / 2)), cx = W / 2,
cy = H / 2, for the stored image size W x H (then scaled with the image as usual).
"""
import math
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence

import cv2
import numpy as np
import torch
from numpy.typing import ArrayLike

from .. import geometry
from . import io

__all__ = ["scale_intrinsics_to_size", "resize_image", "to_chw", "to_map", "stack_samples", "DEFAULT_FOV_DEG",
           "intrinsics_from_fov", "FovDefaultIntrinsics", "SnippetDataset"]

DEFAULT_FOV_DEG = 75.0


def scale_intrinsics_to_size(K: np.ndarray | torch.Tensor, orig_size: tuple[int, int],
                             new_size: tuple[int, int]) -> np.ndarray:
    """K (3, 3) of an image of orig_size (H, W) rescaled to new_size (H, W): fx, cx by
    W_new / W_orig; fy, cy by H_new / H_orig. Returns a float64 copy."""
    K = torch.as_tensor(np.asarray(K, dtype=np.float64))
    return geometry.scale_intrinsics(K, new_size[1] / orig_size[1], new_size[0] / orig_size[0]).numpy()


def resize_image(img: np.ndarray, height: int | None, width: int | None) -> np.ndarray:
    """(H, W, C) image resized to (height, width): cv2.INTER_AREA when shrinking both axes,
    cv2.INTER_LINEAR otherwise; returned unchanged if height/width are None or equal."""
    if height is None or width is None or img.shape[:2] == (height, width):
        return img
    shrink = height <= img.shape[0] and width <= img.shape[1]
    out = cv2.resize(img, (int(width), int(height)),
                     interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return out.reshape(int(height), int(width), *img.shape[2:])


def to_chw(img: np.ndarray) -> torch.Tensor:
    """(H, W, C) numpy image -> (C, H, W) tensor (same dtype, contiguous)."""
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))


def to_map(a: ArrayLike, dtype: torch.dtype | None = None) -> torch.Tensor:
    """(H, W) or (H, W, C) array -> (C, H, W) tensor (C = 1 for (H, W)), cast to dtype if given."""
    a = np.asarray(a)
    if a.ndim == 2:
        a = a[..., None]
    t = to_chw(a)
    return t if dtype is None else t.to(dtype)


def stack_samples(items: Sequence[Mapping[str, torch.Tensor]], keys: Iterable[str] | None = None
                  ) -> dict[str, torch.Tensor]:
    """A batch of samples: each key's tensors stacked on a new first axis (the keys of the first
    sample, or ``keys`` only)."""
    return {k: torch.stack([it[k] for it in items]) for k in (items[0] if keys is None else keys)}


def intrinsics_from_fov(width: float, height: float, fov_deg: float = DEFAULT_FOV_DEG) -> np.ndarray:
    """K (3, 3) float64 of a pinhole camera with square pixels and horizontal field of view
    fov_deg: fx = fy = W / (2 tan(fov / 2)), cx = W / 2, cy = H / 2."""
    if not 0 < fov_deg < 180:
        raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
    f = width / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


class FovDefaultIntrinsics:
    """Mixin of the loaders whose files may hold no intrinsics: K from the user, else from the
    field of view of the stored image size."""

    def _init_intrinsics(self, K, fov_deg):
        self.user_K = None if K is None else np.asarray(K, dtype=np.float64)
        self.fov_deg = DEFAULT_FOV_DEG if fov_deg is None else fov_deg

    def _default_K(self, orig_size, entry):
        if self.user_K is not None:
            return self.user_K
        return intrinsics_from_fov(orig_size[1], orig_size[0], self.fov_deg)


class SnippetDataset(torch.utils.data.Dataset):
    """Base class: entries of file paths -> sample dicts (see the module docstring).

    An entry is a dict with "target" (path), "sources" (list of paths), "K" (3, 3) at the stored
    resolution or None (then ``self._default_K(orig_size, entry)``), optional "right" (path) and
    "baseline" (float), "gt" (dict of key -> (loader name, path)) and "extra" (dict of
    tensors). Subclasses build entries and call ``self._finish(candidates)``.
    """

    def __init__(self, height: int | None, width: int | None, stereo: bool = False, skip_bad: bool = False,
                 verify: bool = False) -> None:
        if (height is None) != (width is None):
            raise ValueError("give both height and width, or neither (keep the stored size)")
        self.height = None if height is None else int(height)
        self.width = None if width is None else int(width)
        self.stereo = bool(stereo)
        self.skip_bad = bool(skip_bad)
        self.verify = bool(verify)
        self.entries = []
        self.names = []
        self.skipped = 0
        self.skipped_reasons = []

    # -- building ------------------------------------------------------------------------
    def _entry_files(self, entry):
        files = [entry["target"], *entry["sources"]]
        if self.stereo:
            files.append(entry["right"])
        files += [p for _, p in entry.get("gt", {}).values()]
        return files

    def _check(self, entry):
        for path in self._entry_files(entry):
            if not os.path.isfile(path):
                raise FileNotFoundError(f"{path}: no such file")
        if self.verify:
            self._load(entry)

    def _reject(self, error):
        if not self.skip_bad:
            raise error
        self.skipped += 1
        self.skipped_reasons.append(str(error))

    def _finish(self, candidates):
        """candidates: iterable of (name, entry or an exception to reject)."""
        for name, entry in candidates:
            if isinstance(entry, Exception):
                self._reject(entry)
                continue
            try:
                self._check(entry)
            except (FileNotFoundError, io.DataFileError) as e:
                self._reject(e)
                continue
            self.entries.append(entry)
            self.names.append(name)
        if self.skipped:
            warnings.warn(f"{type(self).__name__}: skipped {self.skipped} bad sample(s) "
                          f"(skip_bad=True); first: {self.skipped_reasons[0]}", stacklevel=3)

    # -- loading -------------------------------------------------------------------------
    def _default_K(self, orig_size, entry):
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.entries)

    def _image(self, path, orig_size):
        img = io.read_image(path)
        if orig_size is not None and img.shape[:2] != orig_size:
            raise io.DataFileError(path, f"image size {img.shape[:2]} differs from the target "
                                         f"frame's {orig_size}")
        return img

    def _load(self, entry):
        target = self._image(entry["target"], None)
        orig = target.shape[:2]
        H, W = (self.height, self.width) if self.height is not None else orig
        sample = {"target": to_chw(resize_image(target, H, W))}
        sources = [resize_image(self._image(p, orig), H, W) for p in entry["sources"]]
        sample["sources"] = torch.stack([to_chw(s) for s in sources]) if sources else \
            torch.zeros(0, 3, H, W)
        K = entry["K"] if entry.get("K") is not None else self._default_K(orig, entry)
        sample["K"] = torch.from_numpy(scale_intrinsics_to_size(K, orig, (H, W))).float()
        if self.stereo:
            sample["target_right"] = to_chw(resize_image(self._image(entry["right"], orig), H, W))
            sample["baseline"] = torch.tensor(entry["baseline"], dtype=torch.float32)
        sample["orig_size"] = torch.tensor(orig, dtype=torch.int64)
        for key, (kind, path) in entry.get("gt", {}).items():
            sample.update(self._load_gt(key, kind, path, entry))
        sample.update(entry.get("extra", {}))
        return sample

    def _load_gt(self, key, kind, path, entry):
        if kind == "flow_png":
            flow, valid = io.read_kitti_flow_png(path)
            return {f"{key}_gt": to_map(flow), f"{key}_valid": to_map(valid)}
        if kind == "disp_png":
            disp, valid = io.read_kitti_disparity_png(path)
            return {f"{key}_gt": to_map(disp), f"{key}_valid": to_map(valid)}
        if kind == "obj_map":
            img = io._imread(path, cv2.IMREAD_UNCHANGED)
            if img.ndim == 3:
                img = img[..., 0]
            return {key: to_map(img.astype(np.int64)),
                    "moving_gt": to_map((img > 0).astype(np.float32))}
        if kind == "mask_png":
            return {key: to_map(io.read_png_mask(path))}
        if kind == "flo":
            return {key: to_map(io.read_flo(path))}
        raise ValueError(f"unknown ground-truth kind {kind!r}")

    def __getitem__(self, i: int) -> dict:
        return self._load(self.entries[i])
