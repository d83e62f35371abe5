"""SyntheticSnippets: the synthetic world as a torch Dataset of 3-frame snippets."""
import torch

from .render import render_sequence

# Disjoint worlds for training, testing (held out) and validation (choosing hyper-parameters such as the
# moving-mask threshold).
SEED_BASES = {"train": 0, "test": 1_000_000, "validation": 2_000_000}
TRAIN_SEED_BASE, TEST_SEED_BASE = SEED_BASES["train"], SEED_BASES["test"]


class SyntheticSnippets(torch.utils.data.Dataset):
    """3-frame snippets (target = middle frame) of rendered sequences.

    Items have the layout of the real-data loaders: ``target`` (3,H,W), ``sources`` (2,3,H,W)
    (previous, next), ``K`` (3,3), with stereo ``target_right`` (3,H,W) and ``baseline``; and
    the ground truth: ``depth_gt`` (1,H,W), ``flow_gt`` (2,H,W) target -> next frame,
    ``occlusion_gt`` (1,H,W) of that flow, ``moving_gt`` (1,H,W), ``poses`` (3,4,4)
    camera-to-world of the three frames, ``sequence`` and ``frame`` indices.
    Train, test and validation worlds come from disjoint seeds.
    """

    def __init__(self, split: str = "train", num_sequences: int = 4, frames_per_sequence: int = 20, height: int = 128,
                 width: int = 416, stereo: bool = False, cache_dir: str | None = None, **options) -> None:
        if split not in SEED_BASES:
            raise ValueError(f"SyntheticSnippets: split must be one of {', '.join(map(repr, SEED_BASES))}, "
                             f"got {split!r}")
        if frames_per_sequence < 3:
            raise ValueError(f"SyntheticSnippets: frames_per_sequence must be >= 3, got {frames_per_sequence}")
        base = SEED_BASES[split]
        self.stereo = stereo
        self.sequences = [render_sequence(base + k, frames_per_sequence, height, width, cache_dir=cache_dir,
                                          stereo=stereo, **options) for k in range(num_sequences)]
        self.index = [(k, i) for k in range(num_sequences) for i in range(1, frames_per_sequence - 1)]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, n: int) -> dict:
        k, i = self.index[n]
        seq = self.sequences[k]
        item = {
            "target": seq["images"][i], "sources": torch.stack([seq["images"][i - 1], seq["images"][i + 1]]),
            "K": seq["K"], "depth_gt": seq["depth"][i], "flow_gt": seq["flow_forward"][i],
            "occlusion_gt": seq["occlusion"][i], "moving_gt": seq["moving_mask"][i], "poses": seq["poses"][i - 1:i + 2],
            "sequence": torch.tensor(k), "frame": torch.tensor(i),
        }
        if self.stereo:
            item["target_right"] = seq["images_right"][i]
            item["baseline"] = seq["baseline"]
        return item



def flow_statistics(flow: torch.Tensor, valid: torch.Tensor | None = None) -> dict[str, float]:
    """Flow magnitude relative to the image width over the valid pixels of (N, 2, H, W) flows (valid:
    (N, 1, H, W) bool, default all): mean, median and 90th percentile."""
    magnitude = flow.norm(dim=1, keepdim=True) / flow.shape[-1]
    values = magnitude[valid] if valid is not None else magnitude.flatten()
    return {"flow_mean_per_width": float(values.mean()), "flow_median_per_width": float(values.median()),
            "flow_p90_per_width": float(values.quantile(0.9))}


def world_statistics(dataset: SyntheticSnippets) -> dict[str, float]:
    """What a set of worlds asks of the tasks: the flow statistics of its target -> next flows and the
    fractions of occluded and of moving pixels (next to KITTI 2015's, docs/results.md)."""
    items = [dataset[n] for n in range(len(dataset))]
    flows = torch.stack([it["flow_gt"] for it in items])
    occluded = torch.stack([it["occlusion_gt"] for it in items]) > 0.5
    moving = torch.stack([it["moving_gt"] for it in items]) > 0.5
    return {**flow_statistics(flows), "occluded_fraction": float(occluded.float().mean()),
            "moving_fraction": float(moving.float().mean())}
