"""Typed run configuration: dataclasses, presets, YAML/JSON files and
command-line overrides (``--set section.field=value``), validated before any
work starts. The whole configuration is saved next to every checkpoint."""
import dataclasses
import difflib
import json
import math
import os
import re
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, List, Optional

from .atomic import atomic_write

STAGE_KINDS = ("depth_motion", "flow")
KITTI_SPLITS = ("eigen_zhou", "all")
PRESETS = ("default", "synthetic-long", "kitti-mono", "kitti-stereo")
PRECISIONS = ("fp32", "bf16")
SOURCES = ("synthetic", "kitti", "video", "frames")
# The method's choices, here so that validation needs no method module (epc.models, epc.losses and
# epc.metrics read them from here).
FLOW_COSTS = ("dot", "cosine")      # OptFlowNet's cost volume
INITS = ("he", "pytorch")           # the networks' initialisations
REPROJECTIONS = ("min", "inside_mean")                        # L_vs(D) without flow
FC_REGIONS = ("occluded", "occluded_or_out_of_view", "all")   # where L_fc applies
# What a calibrated moving mask may threshold (epc.metrics.SEGMENTATION_STATISTICS describes each).
SEGMENTATION_STATISTIC_NAMES = ("motion", "motion_over_depth", "flow_residual")
MAX_PIXELS = 2**31 - 1   # the C++ operators index an image plane with 32-bit integers


@dataclass
class DataConfig:
    # "synthetic" (built in), "kitti" (KITTI raw), "video" (a video file or a folder of videos) or
    # "frames" (a folder of frames or a folder of frame folders); all but synthetic need root.
    source: str = "synthetic"
    root: Optional[str] = None
    # KITTI training frames: "eigen_zhou" = every frame of the drives outside the 28 Eigen test drives,
    # SfMLearner's static frames removed (the paper's training set); "all" = every frame under root.
    split: str = "eigen_zhou"
    split_file: Optional[str] = None   # an explicit list of training frames instead (split then only filters it)
    allow_test_drives: bool = False    # train on frames of the Eigen test drives (refused unless true)
    height: int = 64
    width: int = 192
    batch_size: int = 4
    stereo: bool = False
    train_sequences: int = 6           # synthetic: worlds (seeds 0..n-1) for training
    test_sequences: int = 2            # synthetic: held-out worlds (disjoint seeds)
    validation_sequences: int = 2      # synthetic: worlds that choose the moving-mask threshold (0: none)
    frames_per_sequence: int = 40
    cache_dir: Optional[str] = "~/.cache/epc/synthetic"
    # Own footage (video, frames): [fx, fy, cx, cy] at the stored size, else a horizontal field of view
    # (None: the loaders' 75 degrees); the last held_out_fraction of each video's frames (at least 3) is
    # never trained on and scored by view synthesis at every stage end (0: no held-out part).
    intrinsics: Optional[List[float]] = None
    fov_deg: Optional[float] = None
    held_out_fraction: float = 0.1


@dataclass
class ModelConfig:
    depth_width: float = 0.25
    motion_width: float = 0.5
    flow_width: float = 0.25
    # OptFlowNet's cost volume: "dot" (PWC-Net's) or "cosine" (per-pixel unit features; the synthetic
    # presets', measured in docs/results.md); its initialisation: "he" (NVlabs' PWC-Net) or "pytorch".
    flow_cost: str = "cosine"
    flow_init: str = "he"
    motion_init: str = "he"            # MotionNet's: "he" or "pytorch" (epc.models.MotionNet)
    # DepthNet's: "pytorch" or "he" (but the disparity heads; "he" ends the whole run worse: docs/method.md)
    depth_init: str = "pytorch"
    max_disp: float = 10.0             # disp = max_disp * sigmoid + min_disp (SfMLearner)
    min_disp: float = 0.01


@dataclass
class StageWeights:
    """A stage's loss weights, the lambdas of Algorithm 1 by the paper's names. A weight left out (of a
    file, or of StageWeights(...)) is 0: that term is off in the stage."""

    dvs: float = 0.0   # view synthesis of the target from the sources through depth and motion, L_vs(D)
    fvs: float = 0.0   # view synthesis through the flow, L_vs(F)
    ds: float = 0.0    # depth (disparity) smoothness, L_s(D)
    fs: float = 0.0    # flow smoothness, L_s(F)
    dc: float = 0.0    # depth consistency, L_dc
    mc: float = 0.0    # rigid-motion consistency, L_mc
    fc: float = 0.0    # flow consistency with the rigid flow (where: TrainConfig.fc_region), L_fc


@dataclass
class StereoWeights:
    """The stereo terms' weights, trained in the depth stages; a file that leaves one out keeps its default
    below (the default run's)."""

    cvs: float = 4.0   # stereo view synthesis, L_vs(I_c)
    cs: float = 0.1    # smoothness of the partner's disparity, L_s(I_c)
    lr: float = 1.0    # left-right disparity consistency, L_lr


@dataclass
class StageConfig:
    name: str
    train: str                          # which networks learn: "depth_motion" or "flow"
    # In a file: weights: {dvs: 1, ds: 0.01} (the others 0); on the command line: stages.0.weights.ds=0.01.
    # A stage saved with a positional lambdas list [dvs, fvs, ds, fs, dc, mc, fc] reads as these.
    weights: StageWeights
    alpha_s: float
    lr: float
    steps: int


def algorithm1(steps_depth: int, steps_flow: int, steps_depth_round: int, steps_flow_round: int, rounds: int = 2,
               lr: float = 2e-4, lr_round: float = 2e-5, fc: float = 0.005, ds: float = 1.0,
               mc: float = 0.25, lr_flow_round: Optional[float] = None, lr_flow: Optional[float] = None
               ) -> list[StageConfig]:
    """The stages of the paper's Algorithm 1 (ds: lambda_ds of the depth stages, mc: lambda_mc of the
    rounds, lr_flow: stage 2's learning rate, default lr, lr_flow_round: the learning rate of the rounds'
    flow stages, default lr_round; the paper's 1, 0.25, 2e-4 and 2e-5)."""
    lr_flow_round = lr_round if lr_flow_round is None else lr_flow_round
    lr_flow = lr if lr_flow is None else lr_flow
    # Every stage gets its own StageWeights, so that a --set of one stage's weight changes that stage only.
    stages = [StageConfig("1_depth_motion", "depth_motion", StageWeights(dvs=1.0, ds=ds),
                          alpha_s=0.0, lr=lr, steps=steps_depth),
              StageConfig("2_flow", "flow", StageWeights(fvs=1.0, fs=1.0),
                          alpha_s=0.0, lr=lr_flow, steps=steps_flow)]
    for r in range(1, rounds + 1):
        stages.append(StageConfig(f"3a_depth_round{r}", "depth_motion", StageWeights(dvs=1.0, ds=ds, dc=0.05, mc=mc),
                                  alpha_s=0.01, lr=lr_round, steps=steps_depth_round))
        stages.append(StageConfig(f"3b_flow_round{r}", "flow", StageWeights(fvs=1.0, fs=1.0, fc=fc),
                                  alpha_s=0.01, lr=lr_flow_round, steps=steps_flow_round))
    return stages


def synthetic_schedule(steps_depth: int, steps_flow: int, steps_depth_round: int, steps_flow_round: int
                       ) -> list[StageConfig]:
    """Algorithm 1 with the synthetic presets' measured departures (docs/method.md, section 6): lambda_ds
    0.01, every flow stage at lr 2e-3, lambda_mc 0 in the rounds; lambda_fc stays the paper's 0.005 (over
    TrainConfig.fc_region): a larger one teaches OptFlowNet the rigid flow on the moving cars too."""
    return algorithm1(steps_depth, steps_flow, steps_depth_round, steps_flow_round, ds=0.01, mc=0.0,
                      lr_flow=2e-3, lr_flow_round=2e-3)


@dataclass
class TrainConfig:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    # The default run: Algorithm 1 shortened to minutes on 2 CPU cores, with measured departures:
    # lambda_ds 0.01, the flow stages at lr 2e-3, lambda_mc 0 in the rounds (docs/method.md, section 6;
    # numbers in docs/results.md).
    stages: List[StageConfig] = field(default_factory=lambda: synthetic_schedule(2200, 2000, 70, 500))
    # L_vs(D) where no flow exists (stage 1): "min" = per-pixel minimum over the sources (monodepth2),
    # "inside_mean" = the paper's sum over sources (V = 1) over in-view matches; see
    # epc.losses.rigid_view_synthesis_without_flow.
    reprojection: str = "min"
    # Where L_fc teaches OptFlowNet the rigid flow: "occluded" (1 - V, the paper's formula), leaving the
    # visible pixels, moving cars included, to the photometric terms; "occluded_or_out_of_view" (also where
    # the rigid match leaves the source, which the paper counts as non-visible too) or "all" (the paper's
    # ablation "EPC++ all region"); see epc.losses.flow_consistency_region.
    fc_region: str = "occluded"
    # L_vs(F) and L_s(F) on the finest flow_scales of the 4 scales (null: all four, the paper's; 1, the
    # synthetic presets', as UFlow: docs/method.md, section 6).
    flow_scales: Optional[int] = 1
    # What the held-out moving mask thresholds once its threshold is chosen on the validation worlds
    # (eval.json "segmentation_calibrated"; epc.metrics.SEGMENTATION_STATISTICS): "motion" =
    # ||M_d|| (the paper's), "motion_over_depth", "flow_residual". The fixed-threshold "segmentation" is
    # the paper's ||M_d|| > 0.5 m always.
    segmentation_statistic: str = "motion"
    seed: int = 0
    precision: str = "fp32"
    channels_last: bool = True         # networks and their inputs in channels-last (NHWC) memory format
    threads: Optional[int] = None      # torch threads (default: torch's choice)
    checkpoint_every: int = 100        # steps; also at every stage end
    log_every: int = 10
    image_every: int = 200
    eval_batches: Optional[int] = None  # limit held-out evaluation batches (None: all)
    # Held-out evaluation before the first step and every curve_every steps inside the stages (besides every
    # stage end), for the learning curves (eval.json "curve", curves.png, TensorBoard heldout/*); None: stage
    # ends only. 200: 10 points inside the default run's stage 1, 9 inside 2_flow, 2 inside each 500-step
    # round.
    curve_every: Optional[int] = 200
    # cvs, cs and lr (left-right): the paper's 4 and 10, but cs scaled with lambda_ds as the synthetic schedule
    # scales it (0.01 for the paper's 1): at 10 DepthNet's right disparity is held a thousand times
    # smoother than its left one (stereo stage 1, seed 0: abs_rel 0.241 at 10, 0.227 at 0.1). In a file:
    # stereo_weights: {cs: 10}; on the command line: stereo_weights.cs=10 (a positional [cvs, cs, lr] in a
    # saved run reads as these).
    stereo_weights: StereoWeights = field(default_factory=StereoWeights)


PAPER_STEREO_WEIGHTS = {"cvs": 4.0, "cs": 10.0, "lr": 1.0}   # cvs, cs the paper's; lr unstated in the paper

# The stereo runs' disparity range, the paper's: disp = 0.3 sigmoid (depth beyond 3.3 m). The stereo
# match of a pixel lies fx * baseline * disp pixels away; with fx = 0.58 W (KITTI's and the synthetic
# world's) and KITTI's 0.54 m baseline that is 0.047 W at DepthNet's start (sigmoid 0.5) and at most
# 0.094 W. The mono range 10 sigmoid + 0.01 starts at 1.6 W: every match outside the partner image, no
# stereo gradient (docs/method.md, section 5).
STEREO_DISPARITY_RANGE = {"max_disp": 0.3, "min_disp": 0.0}


class ConfigError(ValueError):
    """A configuration that validates but cannot learn on its data (found once the data is read)."""


def check_stereo_reach(config: TrainConfig, K: Any, baseline: float, width: int) -> None:
    """ConfigError where DepthNet's starting disparity (max_disp sigmoid(0) + min_disp) puts the stereo
    match of a pixel more than half the image away: the stereo terms would then have no gradient."""
    m = config.model
    start = 0.5 * m.max_disp + m.min_disp
    shift = float(K[0][0]) * abs(float(baseline)) * start
    if shift > 0.5 * width:
        raise ConfigError(f"model.max_disp = {m.max_disp:g}, model.min_disp = {m.min_disp:g}: DepthNet starts at "
                          f"disparity {start:.3g} 1/m, a stereo shift of {shift:.0f} px in a {width}-px image, where "
                          f"the stereo terms have no gradient; use --stereo's range (max_disp "
                          f"{STEREO_DISPARITY_RANGE['max_disp']:g}, min_disp {STEREO_DISPARITY_RANGE['min_disp']:g})")


def with_stereo(config: TrainConfig) -> TrainConfig:
    """The configuration trained with the stereo partner (``--stereo``): data.stereo on and the stereo
    disparity range (STEREO_DISPARITY_RANGE); ``--set model.max_disp=...`` after it still wins."""
    config.data.stereo = True
    for name, value in STEREO_DISPARITY_RANGE.items():
        setattr(config.model, name, value)
    return config


def preset(name: str) -> TrainConfig:
    """'default' (synthetic, minutes on a CPU), 'synthetic-long' (the same world and networks, more
    steps in every stage), 'kitti-mono', 'kitti-stereo' (the paper's settings)."""
    if name == "default":
        return TrainConfig()
    if name == "synthetic-long":
        return TrainConfig(stages=synthetic_schedule(8_000, 4_000, 500, 1_000), checkpoint_every=500, curve_every=500)
    if name in ("kitti-mono", "kitti-stereo"):
        stereo = name == "kitti-stereo"
        data = DataConfig(source="kitti", height=256, width=832, batch_size=4, stereo=stereo, cache_dir=None)
        # The paper bounds disparity to (0, 0.3) (mono and stereo); the synthetic mono default keeps
        # SfMLearner's 10 sigmoid + 0.01.
        model = ModelConfig(depth_width=1.0, motion_width=1.0, flow_width=1.0, flow_cost="dot",
                            **STEREO_DISPARITY_RANGE)
        stages = algorithm1(145_000 if stereo else 180_000, 100_000, 10_000, 30_000, fc=0.02 if stereo else 0.005)
        if stereo:   # the paper's stereo depth stage: l_ds = 1.0, l_dvs = 2.5
            for s in stages:
                if s.train == "depth_motion":
                    s.weights.dvs = 2.5
        return TrainConfig(data=data, model=model, stages=stages, reprojection="inside_mean", fc_region="occluded",
                           flow_scales=None, stereo_weights=StereoWeights(**PAPER_STEREO_WEIGHTS),
                           checkpoint_every=2000, log_every=50, image_every=1000)
    raise ValueError(f"unknown preset {name!r}: choose from {', '.join(repr(p) for p in PRESETS)}")


def to_dict(config: TrainConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


def from_dict(data: dict[str, Any]) -> TrainConfig:
    """TrainConfig from a (possibly partial) nested dict, e.g. a YAML or JSON file."""
    if not isinstance(data, dict):
        raise ValueError(f"config: expected a mapping of sections (data, model, stages, ...), got {data!r:.60}")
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
            if not isinstance(value, list):
                raise ValueError(f"config: stages must be a list of stages, got {value!r:.60}")
            value = [_stage(s, f"stages[{k}]") for k, s in enumerate(value)]
        elif f.name == "stereo_weights":
            value = (_positional(StereoWeights, value, "stereo_weights") if isinstance(value, list)
                     else _sub(StereoWeights, value, "stereo_weights"))
        kwargs[f.name] = value
    return dataclasses.replace(base, **kwargs)


def _stage(value, where):
    """A StageConfig from its mapping, its weights by name or, as a positional lambdas list, by position."""
    if isinstance(value, dict):
        value = dict(value)
        if "lambdas" in value:
            if "weights" in value:
                raise ValueError(f"config: {where} gives both weights and lambdas (the same weights by position)")
            value["weights"] = _positional(StageWeights, value.pop("lambdas"), f"{where}.lambdas")
        if "weights" in value:
            value["weights"] = _sub(StageWeights, value["weights"], f"{where}.weights")
    return _sub(StageConfig, value, where)


def _positional(cls, values, where):
    """Weights from a list in the order of cls's fields (how saved runs may hold them)."""
    names = [f.name for f in dataclasses.fields(cls)]
    if not isinstance(values, list) or len(values) != len(names):
        raise ValueError(f"config: {where} must be a list of {len(names)} numbers [{', '.join(names)}], "
                         f"got {values!r:.80}")
    return cls(*values)


def _sub(cls, value, where):
    if dataclasses.is_dataclass(value):
        return value
    if not isinstance(value, dict):
        raise ValueError(f"config: {where} must be a mapping of its fields, got {value!r:.60}")
    unknown = set(value) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"config: unknown keys {sorted(unknown)} in {where}")
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    missing = [n for n in required if n not in value]
    if missing:
        raise ValueError(f"config: {where} lacks {missing} (it needs {required})")
    return cls(**value)


def flatten(config: TrainConfig) -> dict[str, Any]:
    """{dotted key: value} of every field, e.g. 'data.height', 'stages.0.name'."""
    flat = {}

    def walk(value, key):
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{key}.{k}" if key else k)
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for k, v in enumerate(value):
                walk(v, f"{key}.{k}")
        else:
            flat[key] = value

    walk(to_dict(config), "")
    return flat


def differences(a: TrainConfig, b: TrainConfig, selected: Callable[[str], bool] = lambda key: True
                ) -> list[tuple[str, str, str]]:
    """[(key, repr in a, repr in b)] of the selected keys whose values differ ('absent' where a
    key exists on one side only, e.g. a stage more)."""
    fa, fb = flatten(a), flatten(b)
    absent = object()
    out = []
    for k in list(fa) + [k for k in fb if k not in fa]:
        va, vb = fa.get(k, absent), fb.get(k, absent)
        if selected(k) and (va is absent or vb is absent or va != vb):
            out.append((k, "absent" if va is absent else repr(va), "absent" if vb is absent else repr(vb)))
    return out


def load(path: str, base: TrainConfig | None = None) -> TrainConfig:
    """A YAML (.yaml, .yml) or JSON file, laid over ``base`` where given (its sections merge field by
    field, a list such as stages replaces the base's whole) or else over the defaults; ValueError
    naming the file when it is not a usable configuration."""
    with open(path) as f:
        text = f.read()
    try:
        if path.endswith((".yaml", ".yml")):
            import yaml
            try:
                data = yaml.load(text, Loader=_yaml_loader())
            except yaml.YAMLError as e:
                raise ValueError(f"not valid YAML ({e})") from None
            data = data or {}
        else:
            try:
                data = json.loads(text)
            except json.JSONDecodeError as e:
                raise ValueError(f"not valid JSON ({e})") from None
        if base is not None and isinstance(data, dict):
            data = _merged(to_dict(base), data)
        return from_dict(data)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def _merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """base with over's keys laid on it: mappings merge key by key, anything else replaces."""
    out = dict(base)
    for key, value in over.items():
        out[key] = _merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _yaml_loader():
    """PyYAML's SafeLoader reading floats as YAML 1.2 does: YAML 1.1, PyYAML's, wants a dot and a signed
    exponent, so it reads the learning rate ``1e-3`` as the string '1e-3'."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.yaml_implicit_resolvers = {k: list(v) for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
    Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                        |[-+]?\.(?:inf|Inf|INF)
                        |\.(?:nan|NaN|NAN))$""", re.X),
        list("-+0123456789."))
    return Loader


def save(config: TrainConfig, path: str) -> None:
    atomic_write(path, json.dumps(to_dict(config), indent=2))


def apply_override(config: TrainConfig, assignment: str) -> TrainConfig:
    """'data.height=96', 'stages.0.steps=50', 'stages.2_flow.lr=1e-4' (a stage by index or by
    name), 'precision=bf16': the value is parsed as JSON when it can be (numbers, booleans,
    lists, null), else kept as a string; validate() then checks its type and range."""
    if "=" not in assignment:
        raise ValueError(f"--set expects key=value, got {assignment!r}")
    key, raw = assignment.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    target, parts = config, key.split(".")
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        if isinstance(target, list):
            index = _list_index(target, part, key)
            if last:
                target[index] = value
            else:
                target = target[index]
        elif dataclasses.is_dataclass(target) and part in {f.name for f in dataclasses.fields(target)}:
            if last and dataclasses.is_dataclass(getattr(target, part)):
                names = ", ".join(f.name for f in dataclasses.fields(getattr(target, part)))
                raise ValueError(f"--set {key!r}: set its fields one by one, {key}.<field>=value (the fields: {names})")
            if last:
                setattr(target, part, value)
            else:
                target = getattr(target, part)
        elif isinstance(target, StageConfig) and part == "lambdas":
            names = ", ".join(f.name for f in dataclasses.fields(StageWeights))
            stage = ".".join(parts[:depth])
            raise ValueError(f"--set {key!r}: a stage's loss weights go by name, e.g. {stage}.weights.ds=0.01 "
                             f"(the names: {names})")
        else:
            close = _close_keys(key, list(flatten(config)))
            hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
            raise ValueError(f"--set: unknown key {key!r}{hint}")
    return config


def _close_keys(key, keys):
    """The keys nearest to a mistyped one: similarity >= 0.75, within 0.05 of the best (so 'data.heigth'
    names data.height, not data.width too)."""
    scored = sorted(((difflib.SequenceMatcher(None, key, k).ratio(), k) for k in keys), reverse=True)
    return [k for r, k in scored[:3] if r >= 0.75 and r >= scored[0][0] - 0.05]


def _list_index(items, part, key):
    """The index that `part` names in a list: a number in range or, for the stages, a name."""
    names = [s.name for s in items if isinstance(s, StageConfig)]
    if part.isdigit() and int(part) < len(items):
        return int(part)
    if part in names:
        return names.index(part)
    if names:
        listed = ", ".join(f"{i} = {n!r}" for i, n in enumerate(names))
        raise ValueError(f"--set {key!r}: no stage {part!r}; the stages are {listed}")
    raise ValueError(f"--set {key!r}: {part!r} is not an index of this list of {len(items)}")


def _has_type(value, hint):
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union:
        return any(_has_type(value, a) for a in args)
    if origin is list:
        return isinstance(value, list) and all(_has_type(v, args[0]) for v in value)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)


def _type_name(hint):
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union:
        return " or ".join(_type_name(a) for a in args)
    if origin is list:
        return f"a list of {_type_name(args[0])}"
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string",
            type(None): "null"}.get(hint, hint.__name__)


def check_types(obj: Any, where: str = "") -> None:
    """Every field of a (nested) configuration has its declared type: a --set value or a YAML
    file could give data.height = "abc" or a stage's lr = [1]."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value, name = getattr(obj, f.name), f"{where}{f.name}"
        if not _has_type(value, hints[f.name]):
            raise ValueError(f"config: {name} must be {_type_name(hints[f.name])}, got {value!r}")
        for k, item in enumerate(value if isinstance(value, list) else [value]):
            if dataclasses.is_dataclass(item):
                check_types(item, f"{name}.{k}." if isinstance(value, list) else f"{name}.")


def validate(config: TrainConfig) -> TrainConfig:
    """Raises ValueError with a clear message for a configuration that cannot run."""
    check_types(config)
    d, m = config.data, config.model
    if d.height % 8 or d.width % 8 or d.height < 32 or d.width < 32:
        raise ValueError(f"config: data.height and data.width must be multiples of 8 and at least 32 "
                         f"(four output scales of a 7-level DispNet), got {d.height} x {d.width}")
    if d.height * d.width > MAX_PIXELS:
        raise ValueError(f"config: data.height x data.width = {d.height * d.width} pixels is more than the "
                         f"operators' 32-bit pixel indices allow ({MAX_PIXELS})")
    if d.batch_size < 1:
        raise ValueError(f"config: data.batch_size must be >= 1, got {d.batch_size}")
    if d.source not in SOURCES:
        raise ValueError(f"config: data.source must be one of {', '.join(repr(s) for s in SOURCES)}, got {d.source!r}")
    what = {"kitti": "the KITTI raw folder", "video": "a video file or a folder of videos",
            "frames": "a folder of frames or a folder of frame folders"}
    if d.source in what and not d.root:
        raise ValueError(f"config: data.source = {d.source!r} needs --data-root ({what[d.source]})")
    if d.source in ("video", "frames"):
        _check_footage(d, what[d.source])
    if d.split not in KITTI_SPLITS:
        raise ValueError(f"config: data.split must be one of {KITTI_SPLITS}, got {d.split!r}")
    if d.source == "synthetic" and (d.train_sequences < 1 or d.test_sequences < 1 or d.frames_per_sequence < 5):
        raise ValueError("config: synthetic data needs train_sequences >= 1, test_sequences >= 1 and "
                         "frames_per_sequence >= 5 (5-frame odometry snippets)")
    if d.validation_sequences < 0:
        raise ValueError(f"config: data.validation_sequences must be >= 0, got {d.validation_sequences}")
    for name in ("depth_width", "motion_width", "flow_width", "max_disp"):
        if not _positive(getattr(m, name)):
            raise ValueError(f"config: model.{name} must be a finite number > 0, got {getattr(m, name)}")
    if not (math.isfinite(m.min_disp) and m.min_disp >= 0):
        raise ValueError(f"config: model.min_disp must be a finite number >= 0, got {m.min_disp}")
    if m.flow_cost not in FLOW_COSTS:
        raise ValueError(f"config: model.flow_cost must be one of {FLOW_COSTS}, got {m.flow_cost!r}")
    for key in ("flow_init", "motion_init", "depth_init"):
        if getattr(m, key) not in INITS:
            raise ValueError(f"config: model.{key} must be one of {INITS}, got {getattr(m, key)!r}")
    if config.reprojection not in REPROJECTIONS:
        raise ValueError(f"config: reprojection must be one of {REPROJECTIONS}, got {config.reprojection!r}")
    if config.flow_scales is not None and not 1 <= config.flow_scales <= 4:
        raise ValueError(f"config: flow_scales must be null or 1 to 4 (of the flow's 4 scales), "
                         f"got {config.flow_scales}")
    if config.segmentation_statistic not in SEGMENTATION_STATISTIC_NAMES:
        raise ValueError(f"config: segmentation_statistic must be one of {SEGMENTATION_STATISTIC_NAMES}, "
                         f"got {config.segmentation_statistic!r}")
    if config.fc_region not in FC_REGIONS:
        raise ValueError(f"config: fc_region must be one of {FC_REGIONS}, got {config.fc_region!r}")
    if config.precision not in PRECISIONS:
        raise ValueError(f"config: precision must be one of {PRECISIONS}, got {config.precision!r}")
    if not config.stages:
        raise ValueError("config: no stages")
    names = [s.name for s in config.stages]
    if len(set(names)) != len(names):
        raise ValueError(f"config: stage names must be unique, got {names}")
    for k, s in enumerate(config.stages):
        if s.train not in STAGE_KINDS:
            raise ValueError(f"config: stage {s.name!r}: train must be one of {STAGE_KINDS}, got {s.train!r}")
        _check_weights(s.weights, f"stages.{k}.weights", f" (stage {s.name!r})")
        if not _positive(s.lr):
            raise ValueError(f"config: stage {s.name!r}: learning rate must be > 0 (and finite), got {s.lr}")
        if s.steps < 0 or not (math.isfinite(s.alpha_s) and s.alpha_s >= 0):
            raise ValueError(f"config: stage {s.name!r}: steps and alpha_s must be >= 0, got {s.steps} and {s.alpha_s}")
    _check_weights(config.stereo_weights, "stereo_weights")
    for name in ("checkpoint_every", "log_every", "image_every", "threads", "eval_batches", "curve_every"):
        value = getattr(config, name)
        if value is not None and value < 1:
            raise ValueError(f"config: {name} must be >= 1, got {value}")
    return config


def _check_weights(weights, where, which=""):
    """Every loss weight a finite number >= 0; the error names the key, e.g. stages.0.weights.ds."""
    for f in dataclasses.fields(weights):
        value = getattr(weights, f.name)
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"config: {where}.{f.name}{which} must be a finite number >= 0, got {value}")


def _check_footage(d, what):
    """data.root, intrinsics, fov_deg and held_out_fraction of a video or frames source."""
    if not os.path.exists(d.root) or (d.source == "frames" and not os.path.isdir(d.root)):
        kind = "folder" if d.source == "frames" else "file or folder"
        raise ValueError(f"config: data.root {d.root!r}: no such {kind} "
                         f"(data.source = {d.source!r} reads {what})")
    if d.stereo:
        raise ValueError(f"config: data.source = {d.source!r} has no stereo partner (data.stereo must be false)")
    if d.intrinsics is not None and (len(d.intrinsics) != 4 or not all(_positive(v) for v in d.intrinsics)):
        raise ValueError(f"config: data.intrinsics must be 4 finite numbers > 0 [fx, fy, cx, cy] at the stored "
                         f"size, got {d.intrinsics}")
    if d.fov_deg is not None and not (math.isfinite(d.fov_deg) and 0 < d.fov_deg < 180):
        raise ValueError(f"config: data.fov_deg must be in (0, 180) degrees, got {d.fov_deg}")
    if not (math.isfinite(d.held_out_fraction) and 0 <= d.held_out_fraction < 1):
        raise ValueError(f"config: data.held_out_fraction must be in [0, 1), got {d.held_out_fraction}")


def _positive(value):
    return math.isfinite(value) and value > 0
