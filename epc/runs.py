"""Runs: the networks and data a configuration describes, checkpoints, and trained runs loaded
for inference.

    config, nets = load_run("runs/default")                 # a run directory or its checkpoint.pt
    config, networks = load_networks("runs/default")        # the same, ready to run on images
    depth = networks.depth(image)                           # (B, 1, h, w), eval mode, no gradient
    save_weights(config, nets, "weights.pt")                # the networks and configuration alone
    config, networks = load_weights("weights.pt")           # torch.load(weights_only=True) inside

Checkpoints are written atomically (a temporary file, then a rename): a killed run keeps its last
good one. A checkpoint holds the whole configuration; :func:`load_checkpoint` refuses one whose
network shapes or stage list differ from the run that resumes it.
"""
import dataclasses
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from . import config as cfg
from .atomic import atomic_write
from .data.base import resize_image, to_chw
from .data.synthetic import SyntheticSnippets
from .geometry import chain_poses, pose_vec_to_mat, resize_flow, scale_intrinsics
from .hmp import MovingMaskRule
from .models import INPUT_MULTIPLE, DepthNet, MotionNet, OptFlowNet


CHECKPOINT = "checkpoint.pt"
WEIGHTS = "weights.pt"
WEIGHTS_FORMAT = "epc-weights-1"


def build_networks(config: cfg.TrainConfig) -> dict[str, nn.Module]:
    m = config.model
    depth = DepthNet(m.depth_width, m.max_disp, m.min_disp, batch_norm=config.data.stereo,
                     outputs=2 if config.data.stereo else 1, init=m.depth_init)
    nets = {"depth": depth, "motion": MotionNet(m.motion_width, init=m.motion_init),
            "flow": OptFlowNet(m.flow_width, m.flow_cost, m.flow_init)}
    if config.channels_last:   # oneDNN's native layout: no reorders around every convolution
        for net in nets.values():
            net.to(memory_format=torch.channels_last)
    return nets


def build_datasets(config: cfg.TrainConfig) -> tuple[Dataset, Dataset | None]:
    """(training set, held-out set or None): synthetic worlds, KITTI raw (no held-out set), or one's own
    video / frames (held out: the last data.held_out_fraction of each video's frames)."""
    d = config.data
    if d.source == "synthetic":
        return (SyntheticSnippets("train", d.train_sequences, **_synthetic_options(d)),
                SyntheticSnippets("test", d.test_sequences, **_synthetic_options(d)))
    if d.source in ("video", "frames"):   # one's own footage: the held-out part is its last frames
        from .data.footage import footage_snippets
        return footage_snippets(d.root, d.source, d.height, d.width, d.intrinsics, d.fov_deg, d.held_out_fraction)
    from .data.kitti import kitti_training_snippets   # real data: no held-out synthetic evaluation
    return kitti_training_snippets(d.root, d.height, d.width, split=d.split, split_file=d.split_file,
                                   allow_test_drives=d.allow_test_drives, stereo=d.stereo), None


def build_validation_set(config: cfg.TrainConfig) -> Dataset | None:
    """The synthetic validation worlds (data.validation_sequences, apart from the training and held-out
    ones) on which the moving-mask threshold is chosen; None for other data or none asked for."""
    d = config.data
    if d.source != "synthetic" or d.validation_sequences == 0:
        return None
    return SyntheticSnippets("validation", d.validation_sequences, **_synthetic_options(d))


def _synthetic_options(d: cfg.DataConfig) -> dict[str, Any]:
    """SyntheticSnippets' keyword arguments of a data configuration, but the split and world count."""
    return dict(frames_per_sequence=d.frames_per_sequence, height=d.height, width=d.width, stereo=d.stereo,
                cache_dir=os.path.expanduser(d.cache_dir) if d.cache_dir else None)


def save_checkpoint(path: str, state: Mapping[str, Any]) -> None:
    """Atomic: a kill during the write leaves the previous checkpoint intact."""
    atomic_write(path, lambda f: torch.save(state, f), durable=True)


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or resumed; the message names the file, on one line."""


def _unreadable(path, error):
    """Why torch.load failed, in a few words rather than torch's internal text."""
    if os.path.getsize(path) == 0:
        return "the file is empty"
    if isinstance(error, (EOFError, OSError)) or (isinstance(error, RuntimeError) and "zip archive" in str(error)):
        return "it is truncated or corrupt: its data ends early or its zip index is missing"
    if type(error).__name__ == "UnpicklingError":
        return "it was not written by torch.save, or is corrupt"
    first = str(error).splitlines()[0].split(". ")[0] if str(error) else ""
    return f"{type(error).__name__}: {first}"


# What a saved configuration without model.flow_cost and the *_init settings trained with, whatever the defaults.
UNSET_MODEL_SETTINGS = {"flow_cost": "dot", "flow_init": "pytorch", "motion_init": "pytorch", "depth_init": "pytorch"}


def saved_config(data: dict[str, Any]) -> cfg.TrainConfig:
    """The TrainConfig of a saved run; a saved configuration without a setting of UNSET_MODEL_SETTINGS
    reads as what it ran with."""
    if isinstance(data, dict) and isinstance(data.get("model"), dict):
        data = {**data, "model": {**UNSET_MODEL_SETTINGS, **data["model"]}}
    return cfg.from_dict(data)


def read_checkpoint(path: str) -> tuple[dict[str, Any], cfg.TrainConfig]:
    """(state saved by save_checkpoint, its TrainConfig); CheckpointError (a ValueError) naming the
    file when it is not one (truncated, corrupt, some other file, a configuration this version
    cannot read)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise
    except Exception as e:  # pickle / zip errors of a file that is no checkpoint
        raise CheckpointError(f"{path}: cannot be read as a checkpoint of epc.train ({_unreadable(path, e)})") from None
    missing = [k for k in ("config", "networks") if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path}: cannot be read as a checkpoint of epc.train (it holds no "
                              f"{' or '.join(missing)})")
    try:
        return state, saved_config(state["config"])
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{path}: the checkpoint's configuration cannot be read ({e})") from None


def fixed_by_checkpoint(key: str) -> bool:
    """Whether a configuration key (config.flatten) cannot change between a checkpoint and the
    run that resumes it: the networks' shapes (model.*; data.stereo adds DepthNet's batch norm
    and second output) and the stage list that the saved stage index points into."""
    parts = key.split(".")
    return parts[0] == "model" or key == "data.stereo" or (parts[0] == "stages" and parts[-1] in ("name", "train"))


# What a continuation may change beside later stages' steps: how it runs and logs, and where its data lies.
RESUMABLE_KEYS = ("precision", "threads", "checkpoint_every", "log_every", "image_every", "curve_every",
                  "eval_batches", "data.root", "data.cache_dir")


def check_resumable(state: Mapping[str, Any], saved: cfg.TrainConfig, config: cfg.TrainConfig) -> None:
    """CheckpointError naming every key in which ``config`` departs from the checkpoint's configuration
    ``saved`` where a continuation cannot follow: anything but RESUMABLE_KEYS and the steps of the
    stage in progress (not below its step), of a later stage, or of the stage just finished (longer:
    it continues)."""
    stage_index, step = state["stage_index"], state["step"]
    problems = []
    for key, old, new in cfg.differences(saved, config):
        parts = key.split(".")
        if key in RESUMABLE_KEYS:
            continue
        if parts[0] == "stages" and parts[-1] == "steps" and len(parts) == 3 and new != "absent" and old != "absent":
            index, steps = int(parts[1]), int(new)
            if index > stage_index or (index == stage_index and steps >= step) or \
                    (index == stage_index - 1 and step == 0 and steps >= int(old)):
                continue
            why = ("shorter than the step it is at" if index == stage_index else
                   "finished: only the stage just finished can be made longer" if index < stage_index - 1 or
                   step > 0 else "finished: it can be made longer, not shorter")
            problems.append(f"{key}: checkpoint {old}, this run {new} ({why})")
        else:
            problems.append(f"{key}: checkpoint {old}, this run {new}")
    if problems:
        raise CheckpointError(f"--resume: a continuation keeps the checkpoint's configuration but its later stages' "
                              f"steps and {', '.join(RESUMABLE_KEYS)}; refused: " + "; ".join(problems))


def load_checkpoint(path: str, config: cfg.TrainConfig) -> dict[str, Any]:
    """The checkpoint's state, refused with a ValueError listing every key that differs where the
    checkpoint's configuration and this run's must agree."""
    state, saved = read_checkpoint(path)
    differences = cfg.differences(saved, config, fixed_by_checkpoint)
    if differences:
        raise CheckpointError(f"{path}: checkpoint was written by an incompatible configuration: "
                         + "; ".join(f"{key}: checkpoint {old}, this run {new}" for key, old, new in differences))
    return state


@dataclass
class SavedRun:
    """What a trained run's file holds for inference: a checkpoint.pt of epc.train or a weights.pt of
    epc.export (kind), its configuration, the networks' state dicts, and the moving-mask rule that its
    last evaluation calibrated (None where it has none: no validation worlds, or a checkpoint taken
    inside a stage, whose networks the rule was not chosen for)."""

    path: str
    kind: str
    config: cfg.TrainConfig
    networks: Mapping[str, Any]
    mask_rule: MovingMaskRule | None

    def modules(self) -> dict[str, nn.Module]:
        """The configuration's networks holding the saved weights."""
        return _networks_with(self.config, self.networks, self.path)


def read_saved_run(path: str) -> SavedRun:
    """A run directory (its checkpoint.pt, else its weights.pt), a checkpoint.pt or a weights.pt;
    FileNotFoundError / ValueError naming the file otherwise."""
    if os.path.isdir(path):
        found = [os.path.join(path, n) for n in (CHECKPOINT, WEIGHTS) if os.path.isfile(os.path.join(path, n))]
        if not found:
            raise FileNotFoundError(f"{path}: holds neither {CHECKPOINT} (epc.train) nor {WEIGHTS} (epc.export)")
        path = found[0]
    elif not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no checkpoint (expected a run directory of epc.train, its {CHECKPOINT} "
                                f"or a {WEIGHTS} of epc.export)")
    weights = _read_weights(path, refuse=False)
    if weights is not None:
        return weights
    state, config = read_checkpoint(path)
    return SavedRun(path, "checkpoint", config, state["networks"], _checkpoint_mask_rule(state, config))


def _checkpoint_mask_rule(state, config):
    """The calibrated rule of the stage a checkpoint has just finished (its step is 0 and that stage's
    evaluation is in its results), None otherwise."""
    stage_index = state.get("stage_index", 0)
    if state.get("step", 0) != 0 or stage_index < 1 or stage_index > len(config.stages):
        return None
    evaluation = state.get("results", {}).get("stages", {}).get(config.stages[stage_index - 1].name, {})
    return mask_rule_from(evaluation.get("segmentation_calibrated"), config.segmentation_statistic)


def mask_rule_from(fields: Mapping[str, Any] | None, statistic: str) -> MovingMaskRule | None:
    """The rule of the configuration's segmentation_statistic and eval.json's "segmentation_calibrated"
    (its threshold and scale), None where they are absent."""
    if not isinstance(fields, Mapping) or not all(k in fields for k in ("threshold", "scale")):
        return None
    return MovingMaskRule(statistic, float(fields["threshold"]), float(fields["scale"]))


def load_run(path: str) -> tuple[cfg.TrainConfig, dict[str, nn.Module]]:
    """(config, networks) of a trained run: a run directory, its checkpoint.pt or a weights.pt."""
    run = read_saved_run(path)
    return run.config, run.modules()


def _networks_with(config: cfg.TrainConfig, saved: Mapping[str, Any], path: str) -> dict[str, nn.Module]:
    """The configuration's networks holding the saved state dicts; ValueError naming the file and the
    network whose weights do not fit."""
    nets = build_networks(config)
    for name, net in nets.items():
        try:
            net.load_state_dict(saved[name])
        except (KeyError, RuntimeError) as error:
            raise ValueError(f"{path}: the {name} network does not match the saved configuration ({error})") from None
    return nets


def save_weights(config: cfg.TrainConfig, nets: "Mapping[str, nn.Module] | Networks", path: str,
                 mask_rule: MovingMaskRule | None = None) -> str:
    """Writes the three networks' state dicts (plain CPU tensors), the configuration and the
    calibrated moving-mask rule (JSON strings) to ``path`` (a directory: path/weights.pt),
    atomically; readable with ``torch.load(path, weights_only=True)``, which runs no pickled code.
    Returns the file written."""
    if os.path.isdir(path):
        path = os.path.join(path, WEIGHTS)
    modules = nets.nets if isinstance(nets, Networks) else nets
    state = {"format": WEIGHTS_FORMAT, "config": json.dumps(cfg.to_dict(config)),
             "mask_rule": json.dumps(dataclasses.asdict(mask_rule) if mask_rule else None),
             "networks": {name: {k: v.detach().cpu().contiguous() for k, v in modules[name].state_dict().items()}
                          for name in ("depth", "motion", "flow")}}
    save_checkpoint(path, state)
    return path


def _read_weights(path: str, refuse: bool = True) -> SavedRun | None:
    """The SavedRun of a weights.pt, loaded with ``weights_only=True``; for another file a ValueError
    naming it (refuse) or None."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:   # a checkpoint (its random states are refused by weights_only), or no torch file
        if not refuse:
            return None
        raise ValueError(f"{path}: cannot be read as the weights of python -m epc.export ({type(e).__name__}); "
                         "a run's checkpoint.pt is exported with python -m epc.export RUN --out DIR") from None
    if not isinstance(state, dict) or state.get("format") != WEIGHTS_FORMAT:
        if not refuse:
            return None
        raise ValueError(f"{path}: not a weights file of python -m epc.export (no format {WEIGHTS_FORMAT!r})")
    try:
        config = saved_config(json.loads(state["config"]))
        rule = json.loads(state.get("mask_rule", "null"))
        rule = MovingMaskRule(**rule) if rule is not None else None
    except (ValueError, TypeError, KeyError) as e:
        raise ValueError(f"{path}: the configuration cannot be read ({e})") from None
    return SavedRun(path, "weights", config, state["networks"], rule)


def load_weights(path: str, size: Sequence[int] | None = None, device: str | torch.device = "cpu"
                 ) -> tuple[cfg.TrainConfig, "Networks"]:
    """(config, Networks) of a file of :func:`save_weights` (or a directory holding weights.pt),
    loaded with ``weights_only=True``; ValueError / FileNotFoundError naming the file otherwise."""
    if os.path.isdir(path):
        path = os.path.join(path, WEIGHTS)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file (expected the weights of python -m epc.export)")
    return _networks_of(_read_weights(path), size, device)


def _networks_of(run: SavedRun, size, device):
    nets = run.modules()
    size = size or (run.config.data.height, run.config.data.width)
    return run.config, Networks(nets, size, device, run.mask_rule)


MIN_SIZE = 32   # as epc.config.validate: four output scales of a 7-level DispNet


def parse_size(text: str) -> tuple[int, int]:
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


# ----------------------------------------------------------------------------- inference

def load_networks(path: str, size: Sequence[int] | None = None, device: str | torch.device = "cpu"
                  ) -> tuple[cfg.TrainConfig, "Networks"]:
    """(config, Networks) of an epc.train run directory, its checkpoint.pt or a weights.pt of epc.export;
    ValueError / FileNotFoundError naming the file when it is missing or none of these."""
    return _networks_of(read_saved_run(path), size, device)


class Networks:
    """DepthNet, MotionNet and OptFlowNet of a run; inputs (3, h, w) or (B, 3, h, w) at ``size``."""

    def __init__(self, nets: Mapping[str, nn.Module], size: Sequence[int], device: str | torch.device = "cpu",
                 mask_rule: MovingMaskRule | None = None) -> None:
        self.nets = {k: v.to(device).eval() for k, v in nets.items()}
        self.size, self.device = tuple(int(s) for s in size), torch.device(device)
        self.mask_rule = mask_rule   # the run's calibrated moving mask (SavedRun.mask_rule)

    def _x(self, image):
        x = image[None] if image.dim() == 3 else image
        if tuple(x.shape[-2:]) != self.size:
            raise ValueError(f"input of {tuple(x.shape[-2:])}, the networks run at {self.size}")
        return x.to(self.device)

    @torch.no_grad()
    def depth(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 1, h, w) depth (1 / finest disparity), network scale."""
        return (1.0 / self.nets["depth"](self._x(image))[0][:, :1]).float().cpu()

    @torch.no_grad()
    def flows(self, image1: torch.Tensor, image2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(forward F_{1->2}, backward F_{2->1}), each (B, 2, h, w) in network pixels."""
        fw, bw = self.nets["flow"](self._x(image1), self._x(image2), both_directions=True)
        return fw[0].float().cpu(), bw[0].float().cpu()

    @torch.no_grad()
    def poses(self, target: torch.Tensor, prev: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
        """(B, 2, 4, 4) float64: T_{t->t-1}, T_{t->t+1} of MotionNet on (t, t-1, t+1)."""
        vec = self.nets["motion"](torch.cat([self._x(target), self._x(prev), self._x(nxt)], 1)).float().cpu()
        return torch.stack([pose_vec_to_mat(vec[:, k]) for k in range(2)], 1).double()

    def _image(self, rgb, name):
        """An (H, W, 3) RGB image (uint8, uint16, or float in [0, 1]) as a (3, h, w) tensor at the network size."""
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"{name}: expected an (H, W, 3) RGB image, got shape {rgb.shape}")
        scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(rgb.dtype, 1.0)
        small = resize_image(np.asarray(rgb, np.float32) / np.float32(scale), *self.size)
        return to_chw(small)

    @torch.no_grad()
    def depth_of_image(self, rgb: np.ndarray) -> np.ndarray:
        """Depth (H, W) float32 of one RGB image (H, W, 3) of any size (uint8, uint16, or float in [0, 1]):
        resized to the network size, and the depth back to (H, W), bilinear; network scale."""
        depth = self.depth(self._image(rgb, "depth_of_image"))
        return depth[0, 0].numpy() if tuple(rgb.shape[:2]) == self.size else \
            resize_map(depth, rgb.shape[:2]).astype(np.float32)

    @torch.no_grad()
    def flow_of_images(self, rgb1: np.ndarray, rgb2: np.ndarray) -> np.ndarray:
        """Flow 1 -> 2 (H, W, 2) float32 in pixels of two RGB images of one size (as depth_of_image):
        computed at the network size, then resized to (H, W) with its vectors scaled."""
        if rgb1.shape != rgb2.shape:
            raise ValueError(f"flow_of_images: the images differ in shape, {rgb1.shape} and {rgb2.shape}")
        forward, _ = self.flows(self._image(rgb1, "flow_of_images"), self._image(rgb2, "flow_of_images"))
        if tuple(rgb1.shape[:2]) != self.size:
            forward = resize_flow(forward, tuple(rgb1.shape[:2]))
        return forward[0].permute(1, 2, 0).contiguous().numpy().astype(np.float32)

    @torch.no_grad()
    def moving_mask_of_images(self, rgb1: np.ndarray, rgb2: np.ndarray, K: np.ndarray,
                              rgb0: np.ndarray | None = None) -> np.ndarray:
        """The moving mask (H, W) bool of image 1 against image 2 (RGB of one size, as depth_of_image) by
        the run's calibrated rule (mask_rule), as epc.predict draws it: K (3, 3) at the images' size;
        rgb0 the frame before image 1 (MotionNet's triplet; default image 1 itself)."""
        if self.mask_rule is None:
            raise ValueError("moving_mask_of_images: these networks carry no calibrated moving-mask rule (a run "
                             "without validation worlds, or a checkpoint inside a stage): set networks.mask_rule "
                             "to an epc.hmp.MovingMaskRule")
        if rgb1.shape != rgb2.shape:
            raise ValueError(f"moving_mask_of_images: the images differ in shape, {rgb1.shape} and {rgb2.shape}")
        x1, x2 = (self._image(rgb, "moving_mask_of_images") for rgb in (rgb1, rgb2))
        x0 = x1 if rgb0 is None else self._image(rgb0, "moving_mask_of_images")
        H, W = rgb1.shape[:2]
        K_net = scale_intrinsics(torch.as_tensor(np.asarray(K, np.float64)).float()[None], self.size[1] / W,
                                 self.size[0] / H)
        forward, backward = self.flows(x1, x2)
        T = self.poses(x1, x0, x2)[:, 1].float()
        mask = self.mask_rule.mask(self.depth(x1), self.depth(x2), forward, backward, K_net, T)[0, 0].numpy()
        return cv2.resize(mask.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0

    def flow_at(self, sample: Mapping[str, Any], size: Sequence[int]) -> np.ndarray:
        """Flow target -> next source of a dataset sample, (H, W, 2) numpy at ``size`` (vectors scaled)."""
        fw, _ = self.flows(sample["target"], sample["sources"][-1])
        return resize_flow(fw, tuple(size))[0].permute(1, 2, 0).double().numpy()

    def trajectory(self, samples: Iterable[Mapping[str, Any]]) -> np.ndarray:
        """Camera-to-world poses (N, 4, 4) of the frames of consecutive 3-frame snippets (t-1, t, t+1):
        P_0 = I, P_{t+1} = P_t inv(T_{t->t+1}); the first step is inv(T_{1->0}) of the first snippet.
        N = number of snippets + 2."""
        steps = []
        for n, s in enumerate(samples):
            T = self.poses(s["target"], s["sources"][0], s["sources"][1])[0].numpy()
            if n == 0:
                steps.append(np.linalg.inv(T[0]))
            steps.append(T[1])
        return chain_poses(steps)


def resize_map(x: np.ndarray | torch.Tensor, size: Sequence[int]) -> np.ndarray:
    """(h, w) numpy / (1, 1, h, w) tensor map -> (H, W) float64 numpy, bilinear."""
    t = torch.as_tensor(np.asarray(x, np.float64)) if not torch.is_tensor(x) else x.double()
    t = t.reshape(1, 1, *t.shape[-2:])
    return torch.nn.functional.interpolate(t, size=tuple(size), mode="bilinear", align_corners=False)[0, 0].numpy()
