"""``python -m epc.export RUN --out DIR``: a trained run's three networks and its configuration as
DIR/weights.pt, a file of plain tensors and a JSON string, which ``torch.load(path,
weights_only=True)`` reads without running pickled code (a checkpoint.pt also holds the optimizer
and random states and needs weights_only=False).

    python -m epc.export runs/default --out my_weights/          # my_weights/weights.pt
    python -m epc.export runs/default --out my_weights.pt        # a file name ending in .pt: that file
    python -c "import epc; config, nets = epc.load_weights('my_weights/weights.pt')"

--out is a directory, as in epc.train and epc.predict (created; default RUN); a path ending in .pt
names the file itself. The file keeps the run's calibrated moving-mask rule (its statistic, threshold
and depth scale), so epc.predict draws the same mask from it as from the run. epc.predict,
epc.eval --checkpoint and epc.load_networks take a weights.pt (or a folder holding one) wherever they
take a run.
"""
import argparse
import os
import sys
from collections.abc import Sequence

from .runs import WEIGHTS, read_saved_run, save_weights


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m epc.export", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", metavar="RUN", help="a run directory of epc.train or its checkpoint.pt")
    parser.add_argument("--out", metavar="DIR", help=f"the directory to write {WEIGHTS} into (created; default "
                        "RUN), or a file path ending in .pt")
    args = parser.parse_args(argv)
    try:
        run = read_saved_run(args.run)
        config, nets = run.config, run.modules()
    except (ValueError, FileNotFoundError) as error:
        parser.error(str(error))
    out = args.out or (args.run if os.path.isdir(args.run) else os.path.dirname(os.path.abspath(args.run)))
    if out.endswith(".pt") and not os.path.isdir(out):
        parent = os.path.dirname(os.path.abspath(out))
        if not os.path.isdir(parent):
            parser.error(f"--out {out}: the folder {parent} does not exist")
    elif os.path.exists(out) and not os.path.isdir(out):
        parser.error(f"--out {out}: exists and is not a directory (a weights file is named ending in .pt)")
    else:
        os.makedirs(out, exist_ok=True)
    path = save_weights(config, nets, out, run.mask_rule)
    count = sum(p.numel() for net in nets.values() for p in net.parameters())
    print(f"epc.export: wrote {path} ({count:,} parameters; networks at {config.data.height}x{config.data.width})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
