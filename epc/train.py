"""The main job: ``python -m epc.train`` trains DepthNet, MotionNet and
OptFlowNet with Algorithm 1 of EPC++, then evaluates them.

    python -m epc.train                          # built-in synthetic world, minutes on a CPU
    python -m epc.train --stereo                 # adds the stereo terms (and the stereo disparity range)
    python -m epc.train --preset synthetic-long  # the same world, about 4x the steps: under an hour on 2 cores
    python -m epc.train --preset kitti-mono --data-root /data/kitti_raw   # Eigen/Zhou training split
    python -m epc.train --set data.source=video --data-root drive.mp4    # your own footage
    python -m epc.train --config run.yaml --set data.height=96 --set stages.0.steps=50
    python -m epc.train --resume runs/default    # continues at the exact stage and step
    torchrun --nproc_per_node=2 -m epc.train ... # DistributedDataParallel (gloo on CPU)

The run directory (--out, default runs/<preset>) receives config.json,
checkpoint.pt (written atomically: temporary file, then rename), TensorBoard
events (every loss term, the learning rate, pictures of the input, depth,
flow, V and S), eval.json and the per-stage evaluations (epc.training).
"""
import argparse
import math
import os
import sys
from collections.abc import Sequence

from . import config as cfg
from .data.io import DataFileError
from .runs import CheckpointError
from .training import NonFiniteLoss, train


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="default", help="default | synthetic-long | kitti-mono | kitti-stereo")
    parser.add_argument("--config", help="YAML or JSON file with (part of) the configuration")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a field, e.g. data.height=96 or stages.0.steps=50 (repeatable)")
    parser.add_argument("--out", default=None, help="run directory (default runs/<preset>)")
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
    args = parser.parse_args(argv)
    try:
        if args.stereo and args.preset == "kitti-mono" and not args.resume:
            raise ValueError("--stereo with --preset kitti-mono would keep the mono lambdas; use --preset kitti-stereo "
                             "(the paper's stereo schedule: lambda_dvs 2.5, lambda_fc 0.02)")
        if args.resume:
            if not os.path.isfile(os.path.join(args.resume, "config.json")):
                raise ValueError(f"--resume {args.resume}: no config.json (expected a run directory of epc.train)")
            config = cfg.load(os.path.join(args.resume, "config.json"))
        else:
            if args.config and not os.path.isfile(args.config):
                raise ValueError(f"--config {args.config}: no such file")
            config = cfg.load(args.config) if args.config else cfg.preset(args.preset)
            if args.stereo:
                cfg.with_stereo(config)
            if args.precision:
                config.precision = args.precision
            if args.data_root:
                config.data.root = args.data_root
            if args.split_file:
                config.data.split_file = args.split_file
            for s in config.stages:
                s.steps = int(math.ceil(s.steps * args.steps_scale))
            for assignment in args.set:
                cfg.apply_override(config, assignment)
        cfg.validate(config)
    except (ValueError, FileNotFoundError) as error:
        parser.error(str(error))
    out_dir = args.resume or args.out or os.path.join("runs", args.preset)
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
