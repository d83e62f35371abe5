"""epc.protocols.checkpoint's adapters, pinned by hand-derived numbers: the moving mask's depth scale
from the focal length at the ground truth's size, and scene flow's depth of the moved point.
"""
import numpy as np
import pytest
import torch

from epc.protocols import checkpoint as ckpt


class _FakeNets:
    def __init__(self, size, depth):
        self.size, self._depth = size, depth

    def depth(self, image):
        return torch.full((1, 1, *self.size), self._depth)


def test_checkpoint_moving_scale_uses_the_focal_at_gt_size(monkeypatch):
    # Network at 4 x 8 with fx = 10 there; GT at 8 x 16, so fx = 20 at the GT size. disp_occ_0 = 2 px
    # (one invalid pixel): GT depth 20 * 0.54 / 2 = 5.4 m; the network says 2 -> scale 2.7.
    disp = torch.full((1, 8, 16), 2.0)
    disp[0, 0, 0] = 0.0
    sample = {"K": torch.tensor([[10.0, 0, 4], [0, 10.0, 2], [0, 0, 1]]), "disp_gt": disp, "disp_valid": disp > 0,
              "target": torch.zeros(3, 4, 8)}
    nets = _FakeNets((4, 8), 2.0)
    seen = []

    class Parsed:
        def moving(self, threshold):
            return torch.zeros(1, 1, 4, 8)

    def fake_hmp(n, s, scale=None):
        seen.append(scale)
        return None, None, Parsed()

    monkeypatch.setattr(ckpt, "kitti_flow_samples", lambda gt, nets, need_K: lambda stem: sample)
    monkeypatch.setattr(ckpt, "parse_frame_pair", fake_hmp)
    mask, scale = ckpt.moving_predictor("unused", nets)("000000_10", (8, 16))
    assert scale == pytest.approx(2.7, rel=1e-12) and seen == [scale]
    assert mask.shape == (8, 16) and not mask.any()


def test_checkpoint_sceneflow_depth_of_the_moved_point(monkeypatch):
    # D1 uses the depth sampled in frame t+1 where the HMP visibility V > 0.5, the rigid z elsewhere.
    vis = torch.tensor([[[[1.0, 0.9, 0.2, 0.0], [1.0, 0.0, 1.0, 0.0]]]])
    parsed = type("P", (), {"visibility": vis, "sampled_depth": torch.full_like(vis, 4.0),
                            "projected_depth": torch.full_like(vis, 8.0)})()
    sample = {"K": torch.tensor([[100.0, 0, 2], [0, 100.0, 1], [0, 0, 1]])}
    nets = _FakeNets((2, 4), 2.0)
    fw = torch.zeros(1, 2, 2, 4)
    fw[:, 0] = 1.5
    monkeypatch.setattr(ckpt, "kitti_flow_samples", lambda gt, nets, need_K: lambda stem: sample)
    monkeypatch.setattr(ckpt, "parse_frame_pair", lambda n, s, scale=None: (torch.full((2, 1, 2, 4), 2.0), fw, parsed))
    # disp_occ_0 = 27 px: GT depth 100 * 0.54 / 27 = 2 m = the network's depth, ratio 1.
    p0, p1, flow = ckpt.sceneflow_predictor("unused", nets)("000000_10", np.full((2, 4), 27.0))
    np.testing.assert_allclose(p0, np.full((2, 4), 27.0), rtol=1e-12)
    np.testing.assert_allclose(p1, [[13.5, 13.5, 6.75, 6.75], [13.5, 6.75, 13.5, 6.75]], rtol=1e-12)
    assert flow.shape == (2, 4, 2) and np.allclose(flow[..., 0], 1.5) and np.allclose(flow[..., 1], 0)
