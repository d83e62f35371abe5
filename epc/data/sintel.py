"""MPI-Sintel: 3-frame snippets of the training or test scenes, with the flow, occlusion and
invalid-pixel ground truth where the training folders hold it.

Same sample layout, error and skip_bad rules as every loader (epc.data.base; epc.data.kitti's
module docstring has the details).

Example::

    ds = Sintel("MPI-Sintel-complete/", height=None, width=None, pass_name="final")
"""
import os
import re
from collections.abc import Iterable

import numpy as np
import torch

from . import io
from .base import FovDefaultIntrinsics, SnippetDataset

__all__ = ["Sintel"]


class Sintel(FovDefaultIntrinsics, SnippetDataset):
    """MPI-Sintel: ``root/{training,test}/{clean,final}/scene/frame_%04d.png``.

    Samples: target = frame i, sources = (frame i-1, frame i+1), for every frame that has a
    next frame. The first frame of a scene has no previous one: the target stands in for it and
    "has_neighbours" (2,) bool says so (require_previous=True leaves such frames out instead).

    Ground truth (training, original resolution), from flow/, occlusions/, invalid/ where
    present: "flow_gt" (2, H0, W0) = flow i -> i+1 (flow/scene/frame_%04d.flo); "flow_valid"
    (1, H0, W0) all True (Sintel's EPE "all" averages over every pixel, the 'invalid' ones
    included: that reproduces 2.9831 on alley_1); "occlusion_gt" (1, H0, W0) bool (255 in
    occlusions/ = occluded; "noc" EPE uses ~occlusion_gt, "occ" EPE occlusion_gt; the key name
    of epc.data.synthetic); "invalid_gt" (1, H0, W0) bool.

    K: camdata_left/scene/frame_%04d.cam where it exists (Sintel depth training data), else the
    K argument, else the DEFAULT_FOV_DEG default; ``self.intrinsics_source`` says which.
    """

    def __init__(self, root: str, height: int | None, width: int | None, pass_name: str = "final",
                 split: str = "training", scenes: Iterable[str] | None = None, K: np.ndarray | None = None,
                 fov_deg: float | None = None, require_previous: bool = False, stereo: bool = False,
                 skip_bad: bool = False, verify: bool = False) -> None:
        if stereo:
            raise ValueError("Sintel loader: stereo is not supported")
        super().__init__(height, width, False, skip_bad, verify)
        self._init_intrinsics(K, fov_deg)
        base = os.path.join(root, split)
        pdir = os.path.join(base, pass_name)
        if not os.path.isdir(pdir):
            raise FileNotFoundError(f"{pdir}: no such directory (expected "
                                    f"root/{split}/{{clean,final}}/scene/frame_%04d.png)")
        scenes = sorted(os.listdir(pdir)) if scenes is None else list(scenes)
        sources = set()

        def candidates():
            for scene in scenes:
                sdir = os.path.join(pdir, scene)
                if not os.path.isdir(sdir):
                    yield scene, FileNotFoundError(f"{sdir}: no such scene directory")
                    continue
                ids = sorted(int(m.group(1)) for m in (re.match(r"^frame_(\d{4})\.png$", f)
                                                       for f in os.listdir(sdir)) if m)
                for i in ids[:-1]:
                    frame = lambda n: os.path.join(sdir, f"frame_{n:04d}.png")  # noqa: E731
                    has_prev = i - 1 >= ids[0]
                    if not has_prev and require_previous:
                        continue
                    entry = {"target": frame(i), "K": None,
                             "sources": [frame(i - 1) if has_prev else frame(i), frame(i + 1)],
                             "extra": {"has_neighbours": torch.tensor([has_prev, True])},
                             "gt": {}}
                    cam = os.path.join(base, "camdata_left", scene, f"frame_{i:04d}.cam")
                    if os.path.isfile(cam):
                        entry["K"] = io.read_sintel_cam(cam)[0]
                        sources.add("camdata")
                    else:
                        sources.add("given K" if self.user_K is not None else
                                    f"default horizontal FoV {self.fov_deg} deg")
                    for folder, key, kind in (("flow", "flow_gt", "flo"),
                                              ("occlusions", "occlusion_gt", "mask_png"),
                                              ("invalid", "invalid_gt", "mask_png")):
                        if os.path.isdir(os.path.join(base, folder, scene)):
                            ext = ".flo" if kind == "flo" else ".png"
                            entry["gt"][key] = (kind, os.path.join(base, folder, scene,
                                                                   f"frame_{i:04d}{ext}"))
                    yield f"{scene}/frame_{i:04d}", entry

        self._finish(candidates())
        self.intrinsics_source = ", ".join(sorted(sources))

    def _load(self, entry):
        sample = super()._load(entry)
        if "flow_gt" in sample:
            sample["flow_valid"] = torch.ones(1, *sample["flow_gt"].shape[1:], dtype=torch.bool)
        return sample
