"""EPC++: unsupervised joint learning of depth, ego-motion, optical flow and moving-object
segmentation from video, on top of the C++ operators in epc_ops.

The public entry points::

    import epc
    depth_net, motion_net, flow_net = epc.DepthNet(), epc.MotionNet(), epc.OptFlowNet()
    parsed = epc.parse_motion(depth_t, depth_s, flow_ts, flow_st, K, T_ts, alpha_s=0.01)   # the HMP
    total, terms = epc.snippet_losses(...)                      # every loss term of a batch
    config, networks = epc.load_networks("runs/default")        # a trained run, ready for images
    config, networks = epc.load_weights("weights.pt")           # weights of python -m epc.export
    result = epc.training.train(epc.preset("default"), "runs/default")   # Algorithm 1 (python -m epc.train)
    epc.metrics.eval_depth_kitti(gt, pred)                      # the benchmarks' metrics

Layers, lowest first (tests/test_layout.py checks that imports only go down): geometry,
visualize, progress, data; models, hmp, losses, metrics; config, runs, training, protocols,
prediction, profiling; the command lines train, eval, predict, bench, export.
"""
__version__ = "0.1.0"

from . import metrics
from .config import TrainConfig, preset
from .hmp import ParsedMotion, parse_motion
from .losses import LossTerms, LossWeights, snippet_losses, structural_cost
from .models import DepthNet, MotionNet, OptFlowNet
from .runs import Networks, load_networks, load_run, load_weights
from . import training

__all__ = ["DepthNet", "LossTerms", "LossWeights", "MotionNet", "Networks", "OptFlowNet", "ParsedMotion",
           "TrainConfig", "load_networks", "load_run", "load_weights", "metrics", "parse_motion", "preset",
           "snippet_losses", "structural_cost", "training", "__version__"]
