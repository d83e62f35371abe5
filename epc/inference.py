"""Trained networks run on dataset samples: eval mode, no gradient, at one network size.

The datasets of epc.data are built at the network size (height, width); their ground truth stays at
the original resolution, so every prediction is resized back to the GT size here (flow vectors
rescaled, epc.metrics.upsample_flow). Used by ``python -m epc.eval TASK --checkpoint RUN_DIR``.
"""
import numpy as np
import torch

from . import metrics as ev
from .geometry import pose_vec_to_mat


def load(path, size=None, device="cpu"):
    """(config, Networks) of an epc.train run directory or checkpoint; ValueError / FileNotFoundError
    naming the file when it is missing or no compatible checkpoint."""
    from .train import load_run

    config, nets = load_run(path)
    return config, Networks(nets, size or (config.data.height, config.data.width), device)


class Networks:
    """DepthNet, MotionNet and OptFlowNet of a run; inputs (3, h, w) or (B, 3, h, w) at ``size``."""

    def __init__(self, nets, size, device="cpu"):
        self.nets = {k: v.to(device).eval() for k, v in nets.items()}
        self.size, self.device = tuple(int(s) for s in size), torch.device(device)

    def _x(self, image):
        x = image[None] if image.dim() == 3 else image
        if tuple(x.shape[-2:]) != self.size:
            raise ValueError(f"input of {tuple(x.shape[-2:])}, the networks run at {self.size}")
        return x.to(self.device)

    @torch.no_grad()
    def depth(self, image):
        """(B, 1, h, w) depth (1 / finest disparity), network scale."""
        return (1.0 / self.nets["depth"](self._x(image))[0][:, :1]).float().cpu()

    @torch.no_grad()
    def flows(self, image1, image2):
        """(forward F_{1->2}, backward F_{2->1}), each (B, 2, h, w) in network pixels."""
        fw, bw = self.nets["flow"](self._x(image1), self._x(image2), both_directions=True)
        return fw[0].float().cpu(), bw[0].float().cpu()

    @torch.no_grad()
    def poses(self, target, prev, nxt):
        """(B, 2, 4, 4) float64: T_{t->t-1}, T_{t->t+1} of MotionNet on (t, t-1, t+1)."""
        vec = self.nets["motion"](torch.cat([self._x(target), self._x(prev), self._x(nxt)], 1)).float().cpu()
        return torch.stack([pose_vec_to_mat(vec[:, k]) for k in range(2)], 1).double()

    def flow_at(self, sample, size):
        """Flow target -> next source of a dataset sample, (H, W, 2) numpy at ``size`` (vectors scaled)."""
        fw, _ = self.flows(sample["target"], sample["sources"][-1])
        return ev.upsample_flow(fw, tuple(size))[0].permute(1, 2, 0).double().numpy()

    def trajectory(self, samples):
        """Camera-to-world poses (N, 4, 4) of the frames of consecutive 3-frame snippets (t-1, t, t+1):
        P_0 = I, P_{t+1} = P_t inv(T_{t->t+1}); the first step is inv(T_{1->0}) of the first snippet.
        N = number of snippets + 2."""
        steps = []
        for n, s in enumerate(samples):
            T = self.poses(s["target"], s["sources"][0], s["sources"][1])[0].numpy()
            if n == 0:
                steps.append(np.linalg.inv(T[0]))
            steps.append(T[1])
        chain = [np.eye(4)]
        for T in steps:
            chain.append(chain[-1] @ np.linalg.inv(T))
        return np.stack(chain)


def resize_map(x, size):
    """(h, w) numpy / (1, 1, h, w) tensor map -> (H, W) float64 numpy, bilinear."""
    t = torch.as_tensor(np.asarray(x, np.float64)) if not torch.is_tensor(x) else x.double()
    t = t.reshape(1, 1, *t.shape[-2:])
    return torch.nn.functional.interpolate(t, size=tuple(size), mode="bilinear", align_corners=False)[0, 0].numpy()
