"""Typed run configuration: dataclasses, presets, YAML/JSON files and
command-line overrides (``--set section.field=value``), validated before any
work starts. The whole configuration is saved next to every checkpoint."""
import dataclasses
import json
import os
from dataclasses import dataclass, field
from typing import List, Optional

STAGE_KINDS = ("depth_motion", "flow")
PRECISIONS = ("fp32", "bf16")


@dataclass
class DataConfig:
    source: str = "synthetic"          # "synthetic" (built in) or "kitti" (KITTI raw, needs root)
    root: Optional[str] = None         # KITTI raw root for source = "kitti"
    split_file: Optional[str] = None   # KITTI training split (list of frames)
    height: int = 64
    width: int = 192
    batch_size: int = 4
    stereo: bool = False
    train_sequences: int = 6           # synthetic: worlds (seeds 0..n-1) for training
    test_sequences: int = 2            # synthetic: held-out worlds (disjoint seeds)
    frames_per_sequence: int = 40
    cache_dir: Optional[str] = "~/.cache/epc/synthetic"


@dataclass
class ModelConfig:
    depth_width: float = 0.25
    motion_width: float = 0.5
    flow_width: float = 0.25
    max_disp: float = 10.0             # disp = max_disp * sigmoid + min_disp (SfMLearner)
    min_disp: float = 0.01


@dataclass
class StageConfig:
    name: str
    train: str                          # which networks learn: "depth_motion" or "flow"
    lambdas: List[float]                # [dvs, fvs, ds, fs, dc, mc, fc] of Algorithm 1
    alpha_s: float
    lr: float
    steps: int


def algorithm1(steps_depth, steps_flow, steps_depth_round, steps_flow_round, rounds=2, lr=2e-4, lr_round=2e-5,
               fc=0.005):
    """The stages of the paper's Algorithm 1."""
    stages = [StageConfig("1_depth_motion", "depth_motion", [1, 0, 1, 0, 0, 0, 0], 0.0, lr, steps_depth),
              StageConfig("2_flow", "flow", [0, 1, 0, 1, 0, 0, 0], 0.0, lr, steps_flow)]
    for r in range(1, rounds + 1):
        stages.append(StageConfig(f"3a_depth_round{r}", "depth_motion", [1, 0, 1, 0, 0.05, 0.25, 0], 0.01, lr_round,
                                  steps_depth_round))
        stages.append(StageConfig(f"3b_flow_round{r}", "flow", [0, 1, 0, 1, 0, 0, fc], 0.01, lr_round, steps_flow_round))
    return stages


@dataclass
class TrainConfig:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    # The default run: Algorithm 1 shortened to fit about 12 minutes on 2 CPU cores (lr 1e-4 in the
    # consistency rounds instead of the paper's 2e-5, which assumes 180K iterations before them).
    stages: List[StageConfig] = field(default_factory=lambda: algorithm1(600, 400, 70, 70, lr_round=1e-4))
    seed: int = 0
    precision: str = "fp32"
    channels_last: bool = True         # networks and their inputs in channels-last (NHWC) memory format
    threads: Optional[int] = None      # torch threads (default: torch's choice)
    checkpoint_every: int = 100        # steps; also at every stage end
    log_every: int = 10
    image_every: int = 200
    eval_batches: Optional[int] = None  # limit held-out evaluation batches (None: all)
    stereo_weights: List[float] = field(default_factory=lambda: [4.0, 10.0, 1.0])  # cvs, cs, left-right


def preset(name):
    """'default' (synthetic, minutes on a CPU), 'kitti-mono', 'kitti-stereo' (the paper's settings)."""
    if name == "default":
        return TrainConfig()
    if name in ("kitti-mono", "kitti-stereo"):
        stereo = name == "kitti-stereo"
        data = DataConfig(source="kitti", height=256, width=832, batch_size=4, stereo=stereo, cache_dir=None)
        model = ModelConfig(depth_width=1.0, motion_width=1.0, flow_width=1.0)
        stages = algorithm1(145_000 if stereo else 180_000, 100_000, 10_000, 30_000, fc=0.02 if stereo else 0.005)
        if stereo:   # the paper's stereo depth stage: l_ds = 1.0, l_dvs = 2.5
            for s in stages:
                if s.train == "depth_motion":
                    s.lambdas[0] = 2.5
        return TrainConfig(data=data, model=model, stages=stages, checkpoint_every=2000, log_every=50, image_every=1000)
    raise ValueError(f"unknown preset {name!r}: choose from 'default', 'kitti-mono', 'kitti-stereo'")


def to_dict(config):
    return dataclasses.asdict(config)


def from_dict(data):
    """TrainConfig from a (possibly partial) nested dict, e.g. a YAML or JSON file."""
    data = dict(data)
    unknown = set(data) - {f.name for f in dataclasses.fields(TrainConfig)}
    if unknown:
        raise ValueError(f"config: unknown keys {sorted(unknown)}")
    base = TrainConfig()
    kwargs = {}
    for f in dataclasses.fields(TrainConfig):
        if f.name not in data:
            continue
        value = data[f.name]
        if f.name == "data":
            value = _sub(DataConfig, value, "data")
        elif f.name == "model":
            value = _sub(ModelConfig, value, "model")
        elif f.name == "stages":
            value = [_sub(StageConfig, s, f"stages[{k}]") for k, s in enumerate(value)]
        kwargs[f.name] = value
    return dataclasses.replace(base, **kwargs)


def _sub(cls, value, where):
    if dataclasses.is_dataclass(value):
        return value
    unknown = set(value) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"config: unknown keys {sorted(unknown)} in {where}")
    return cls(**value)


def load(path):
    """A YAML (.yaml, .yml) or JSON file."""
    with open(path) as f:
        if path.endswith((".yaml", ".yml")):
            import yaml
            return from_dict(yaml.safe_load(f) or {})
        return from_dict(json.load(f))


def save(config, path):
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(to_dict(config), f, indent=2)
    os.replace(tmp, path)


def apply_override(config, assignment):
    """'data.height=96', 'stages.0.steps=50', 'precision=bf16': the value is parsed as JSON
    when it can be (numbers, booleans, lists, null), else kept as a string."""
    if "=" not in assignment:
        raise ValueError(f"--set expects key=value, got {assignment!r}")
    key, raw = assignment.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    target, parts = config, key.split(".")
    for part in parts[:-1]:
        target = target[int(part)] if isinstance(target, list) else getattr(target, part, None)
        if target is None:
            raise ValueError(f"--set: unknown key {key!r}")
    last = parts[-1]
    if isinstance(target, list):
        target[int(last)] = value
    elif dataclasses.is_dataclass(target) and last in {f.name for f in dataclasses.fields(target)}:
        setattr(target, last, value)
    else:
        raise ValueError(f"--set: unknown key {key!r}")
    return config


def validate(config):
    """Raises ValueError with a clear message for a configuration that cannot run."""
    d = config.data
    if d.height % 8 or d.width % 8 or d.height < 32 or d.width < 32:
        raise ValueError(f"config: data.height and data.width must be multiples of 8 and at least 32 "
                         f"(four output scales of a 7-level DispNet), got {d.height} x {d.width}")
    if d.batch_size < 1:
        raise ValueError(f"config: data.batch_size must be >= 1, got {d.batch_size}")
    if d.source not in ("synthetic", "kitti"):
        raise ValueError(f"config: data.source must be 'synthetic' or 'kitti', got {d.source!r}")
    if d.source == "kitti" and not d.root:
        raise ValueError("config: data.source = 'kitti' needs --data-root (the KITTI raw folder)")
    if d.source == "synthetic" and (d.train_sequences < 1 or d.test_sequences < 1 or d.frames_per_sequence < 5):
        raise ValueError("config: synthetic data needs train_sequences >= 1, test_sequences >= 1 and "
                         "frames_per_sequence >= 5 (5-frame odometry snippets)")
    if config.precision not in PRECISIONS:
        raise ValueError(f"config: precision must be one of {PRECISIONS}, got {config.precision!r}")
    if not config.stages:
        raise ValueError("config: no stages")
    names = [s.name for s in config.stages]
    if len(set(names)) != len(names):
        raise ValueError(f"config: stage names must be unique, got {names}")
    for s in config.stages:
        if s.train not in STAGE_KINDS:
            raise ValueError(f"config: stage {s.name!r}: train must be one of {STAGE_KINDS}, got {s.train!r}")
        if len(s.lambdas) != 7:
            raise ValueError(f"config: stage {s.name!r}: lambdas must be 7 numbers [dvs, fvs, ds, fs, dc, mc, fc]")
        if not s.lr > 0:
            raise ValueError(f"config: stage {s.name!r}: learning rate must be > 0, got {s.lr}")
        if s.steps < 0 or s.alpha_s < 0:
            raise ValueError(f"config: stage {s.name!r}: steps and alpha_s must be >= 0")
    if config.checkpoint_every < 1 or config.log_every < 1:
        raise ValueError("config: checkpoint_every and log_every must be >= 1")
    return config
