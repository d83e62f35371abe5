"""``python -m epc.data.synthetic``: the renderer's frame rates at 128x416.
``python -m epc.data.synthetic stats [KITTI_FLOW_PNG ...]``: the default run's worlds' statistics
(flow magnitude, occluded and moving pixels), and those of KITTI flow ground-truth files beside them."""
import sys

import torch

from ..base import to_chw
from . import render
from .dataset import SyntheticSnippets, flow_statistics, world_statistics

if sys.argv[1:2] == ["stats"]:
    from ..io import read_kitti_flow_png
    for split, worlds in (("train", 6), ("test", 2)):   # the default run's worlds (epc.config.DataConfig)
        stats = world_statistics(SyntheticSnippets(split, worlds, 40, 64, 192, cache_dir="~/.cache/epc/synthetic"))
        print(f"synthetic {split} ({worlds} worlds, 64x192): " + ", ".join(f"{k} {v:.4f}" for k, v in stats.items()))
    for path in sys.argv[2:]:
        flow, valid = read_kitti_flow_png(path)
        flow = to_chw(flow)[None].double()
        stats = flow_statistics(flow, torch.from_numpy(valid)[None, None])
        print(f"{path} ({valid.mean():.1%} of the pixels valid): " + ", ".join(f"{k} {v:.4f}" for k, v in stats.items()))
else:
    for ss in (2, 1):
        for stereo in (False, True):
            wall, cpu = render.benchmark(supersampling=ss, stereo=stereo)
            print(f"render_sequence 128x416, supersampling {ss}x{ss}, stereo {stereo}, {render.RENDER_THREADS} threads: "
                  f"{wall:.1f} frames/s ({cpu:.1f} per CPU second)")
