"""The main job: ``python -m epc.train`` trains DepthNet, MotionNet and
OptFlowNet with Algorithm 1 of EPC++, then evaluates them.

    python -m epc.train                          # built-in synthetic world, minutes on a CPU
    python -m epc.train --stereo                 # adds the stereo terms (and the stereo disparity range)
    python -m epc.train --preset synthetic-long  # {long_ratio:.1f}x the steps ({long_steps:,} against {default_steps:,})
    python -m epc.train --preset kitti-mono --data-root /data/kitti_raw   # Eigen/Zhou training split
    python -m epc.train --set data.source=video --data-root drive.mp4    # your own footage
    python -m epc.train --preset kitti-mono --config run.yaml --set stages.0.steps=50   # run.yaml over the preset
    python -m epc.train --resume runs/default    # continues at the exact stage and step
    python -m epc.train --resume runs/default --set stages.3b_flow_round2.steps=1000   # a stage made longer
    torchrun --nproc_per_node=2 -m epc.train ... # DistributedDataParallel (gloo: the networks train on the CPU)

Layers of the configuration, each over the one before: --preset, --stereo, --config FILE, the
flags (--precision, --data-root, --split-file, --steps-scale), then every --set in order.

The run directory (--out, default runs/<preset>) receives config.json,
checkpoint.pt (written atomically: temporary file, then rename), TensorBoard
events (every loss term, the learning rate, pictures of the input, depth,
flow, V and S), eval.json and the per-stage evaluations (epc.training). An
existing run directory is refused unless --resume continues it or --overwrite
replaces it (its checkpoint, configuration, evaluation and TensorBoard events).

--resume DIR keeps the checkpoint's configuration and applies what can change between a
checkpoint and its continuation: --set of a stage's steps (a stage not yet finished, or the one just
finished, which then continues), of precision, threads, the logging, checkpoint and curve
intervals, data.root or data.cache_dir (the same data at a new place), and --precision,
--data-root, --no-progress. Anything else is refused, naming the flag or key.
"""
import argparse
import math
import os
import shutil
import sys
from collections.abc import Sequence

from . import config as cfg
from .data.io import DataFileError
from .runs import CheckpointError
from .training import NonFiniteLoss, train

# What a run directory holds (epc.training), replaced by --overwrite.
RUN_FILES = ("config.json", "checkpoint.pt", "eval.json", "curves.png", "tensorboard")


def _steps(name: str) -> int:
    return sum(s.steps for s in cfg.preset(name).stages)


def build_parser() -> argparse.ArgumentParser:
    default_steps, long_steps = _steps("default"), _steps("synthetic-long")
    description = __doc__.format(long_ratio=long_steps / default_steps, long_steps=long_steps,
                                 default_steps=default_steps)
    parser = argparse.ArgumentParser(prog="python -m epc.train", description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", help=f"{' | '.join(cfg.PRESETS)} (default: default)")
    parser.add_argument("--config", help="YAML or JSON file with (part of) the configuration, laid over the preset")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a field, e.g. data.height=96 or stages.0.steps=50 (repeatable)")
    parser.add_argument("--out", default=None, help="run directory (default runs/<preset>)")
    parser.add_argument("--overwrite", action="store_true", help="replace the run in an existing --out directory")
    parser.add_argument("--resume", metavar="DIR", help="continue the run in DIR at its exact stage and step")
    parser.add_argument("--stereo", action="store_true",
                        help="train with the stereo partner (stereo terms; disparity range 0.3 sigmoid, the paper's)")
    parser.add_argument("--precision", choices=cfg.PRECISIONS, help="fp32 (default) or bf16 (CPU autocast)")
    parser.add_argument("--data-root", help="data.root: KITTI raw root (kitti presets), a video or folder of videos "
                        "(--set data.source=video), a folder of frames or of frame folders (data.source=frames)")
    parser.add_argument("--split-file", help="KITTI training frame list (default: every frame of the Eigen/Zhou "
                        "split, data.split; frames of the Eigen test drives are refused)")
    parser.add_argument("--steps-scale", type=float, default=1.0, help="multiply every stage's steps (quick runs)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def new_config(args: argparse.Namespace) -> cfg.TrainConfig:
    """The configuration of a new run: the layers in the order the help gives."""
    preset = args.preset or "default"
    if args.stereo and preset == "kitti-mono":
        raise ValueError("--stereo with --preset kitti-mono would keep the mono lambdas; use --preset kitti-stereo "
                         "(the paper's stereo schedule: lambda_dvs 2.5, lambda_fc 0.02)")
    config = cfg.preset(preset)
    if args.stereo:
        cfg.with_stereo(config)
    if args.config:
        if not os.path.isfile(args.config):
            raise ValueError(f"--config {args.config}: no such file")
        config = cfg.load(args.config, base=config)
    if args.split_file:
        config.data.split_file = args.split_file
    for s in config.stages:
        s.steps = int(math.ceil(s.steps * args.steps_scale))
    return config


def resumed_config(args: argparse.Namespace) -> cfg.TrainConfig:
    """The checkpoint's configuration; ValueError naming a flag that a continuation cannot honour
    (the --set keys are checked against the checkpoint by epc.runs.check_resumable)."""
    given = {"--preset": args.preset, "--config": args.config, "--stereo": args.stereo,
             "--split-file": args.split_file, "--steps-scale": args.steps_scale != 1.0,
             "--overwrite": args.overwrite,
             "--out": args.out and os.path.abspath(args.out) != os.path.abspath(args.resume)}
    refused = [flag for flag, value in given.items() if value]
    if refused:
        raise ValueError(f"--resume {args.resume}: {', '.join(refused)} cannot change a run being continued (it keeps "
                         "the checkpoint's configuration; lengthen a stage with --set stages.NAME.steps=N, or start "
                         "a new run in another --out)")
    if not os.path.isfile(os.path.join(args.resume, "config.json")):
        exported = os.path.isfile(os.path.join(args.resume, "weights.pt"))
        raise ValueError(f"--resume {args.resume}: no config.json (expected a run directory of epc.train)"
                         + ("; its weights.pt of epc.export holds no optimizer state or step to continue from"
                            if exported else ""))
    return cfg.load(os.path.join(args.resume, "config.json"))


def prepare_out_dir(args: argparse.Namespace, out_dir: str) -> None:
    """Refuses an existing run directory unless --overwrite, which removes the run's files."""
    existing = [n for n in RUN_FILES if os.path.exists(os.path.join(out_dir, n))]
    if not existing:
        return
    if not args.overwrite:
        raise ValueError(f"--out {out_dir}: holds a run already ({', '.join(existing)}); continue it with "
                         f"--resume {out_dir} or replace it with --overwrite")
    for name in existing:
        path = os.path.join(out_dir, name)
        shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = resumed_config(args) if args.resume else new_config(args)
        if args.precision:
            config.precision = args.precision
        if args.data_root:
            config.data.root = args.data_root
        for assignment in args.set:
            cfg.apply_override(config, assignment)
        cfg.validate(config)
        out_dir = args.resume or args.out or os.path.join("runs", args.preset or "default")
        if not args.resume:
            prepare_out_dir(args, out_dir)
    except (ValueError, FileNotFoundError) as error:
        parser.error(str(error))
    try:
        train(config, out_dir, resume=bool(args.resume), progress=not args.no_progress)
    # Refused before any work: an unusable checkpoint, a missing or unusable data file (each names its file),
    # a configuration its data cannot train.
    except (NonFiniteLoss, CheckpointError, DataFileError, FileNotFoundError, cfg.ConfigError) as error:
        print(f"epc.train: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
