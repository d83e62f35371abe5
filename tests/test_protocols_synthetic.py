"""epc.protocols.synthetic, pinned by hand-derived numbers: the trivial baselines and the networks'
protocol on hand-made datasets, the moving mask from the ground truth, the threshold's calibration
and the inputs moved toward their ground truth.
"""
import math

import numpy as np
import pytest
import torch

from epc import metrics as ev
from epc.geometry import pose_vec_to_mat
from epc.protocols import synthetic as synthetic_eval
from protocol_cases import row, straight_poses


class _Data:
    def __init__(self, items, sequences):
        self.items, self.sequences = items, sequences

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def _item(depth, u, v, occlusion, moving):
    t = lambda a: torch.tensor([[a]], dtype=torch.float32)  # noqa: E731  (1, 1, 4) maps
    return {"depth_gt": t(depth), "flow_gt": torch.cat([t(u), t(v)]), "occlusion_gt": t(occlusion),
            "moving_gt": t(moving)}


def _synthetic_fixture():
    # Training depths: valid (1e-3 < d < 80) are 3, 5, 40: median 5 (mean 16; of every d > 0: 40).
    train = _Data([], [{"depth": torch.tensor([[0.0, 1e-3, 80.0, 90.0, 100.0, 3.0, 5.0, 40.0]])}])
    items = [_item([0.0, 10.0, 4.0, 90.0], [3.0, 0.0, -6.0, 0.0], [4.0, 1.0, 8.0, 0.0], [0.0, 1.0, 0.6, 0.4],
                   [0.0, 1.0, 1.0, 0.0]),
             _item([20.0, 0.0, 0.0, 0.0], [2.0] * 4, [0.0] * 4, [0.0] * 4, [0.0, 0.0, 0.0, 1.0])]
    seqs = [{"poses": torch.from_numpy(straight_poses(5, 1.0))}, {"poses": torch.from_numpy(straight_poses(6, 2.0))}]
    return train, _Data(items, seqs)


def test_synthetic_baselines_by_hand():
    b = synthetic_eval.baselines(*_synthetic_fixture())
    d = b["depth"]
    # Constant 5 m, no median scaling. Image 1: gt 10, 4 (0 and 90 m left out); image 2: gt 20. Mean of images.
    assert d["abs_rel"] == pytest.approx(((5 / 10 + 1 / 4) / 2 + 15 / 20) / 2, rel=1e-12)
    assert d["sq_rel"] == pytest.approx(((25 / 10 + 1 / 4) / 2 + 225 / 20) / 2, rel=1e-12)
    assert d["rmse"] == pytest.approx((math.sqrt(13) + 15) / 2, rel=1e-12)
    assert d["rmse_log"] == pytest.approx((math.sqrt((math.log(2) ** 2 + math.log(1.25) ** 2) / 2)
                                           + math.log(4)) / 2, rel=1e-6)
    assert (d["a1"], d["a2"], d["a3"]) == (0.0, 0.25, 0.25)   # ratios 2, 1.25 | 4
    # Unscaled is the same constant; gt / pred over the scored pixels: 2, 0.8 | 4, median 2.
    assert d["abs_rel_unscaled"] == d["abs_rel"] and d["scale_ratio"] == pytest.approx(2.0)
    # Zero flow: EPE = |gt|, pooled over pixels. occluded = occlusion > 0.5: image 1 pixels 1, 2.
    f = b["flow"]
    assert f["epe_all"] == pytest.approx((5 + 1 + 10 + 0 + 4 * 2) / 8, rel=1e-6)
    assert f["epe_noc"] == pytest.approx((5 + 0 + 4 * 2) / 6, rel=1e-6)
    assert f["epe_occ"] == pytest.approx((1 + 10) / 2, rel=1e-6)
    # Identity poses: positions all at the origin, scale 0, ate = sqrt(sum |gt|^2) / 5 per snippet.
    a = math.sqrt(30) / 5
    o = b["odometry"]
    assert o["ate_mean"] == pytest.approx((a + 2 * a + 2 * a) / 3, rel=1e-9)   # 1 + 2 snippets
    assert o["ate_std"] == pytest.approx(a * math.sqrt(2) / 3, rel=1e-9)
    # Every step of both sequences (4 of 1 m, 5 of 2 m) missed by its whole length; no step's length kept.
    assert o["step_error_median"] == pytest.approx(2.0) and (o["step_ratio_p10"], o["step_ratio_p90"]) == (0.0, 0.0)
    # All static (nothing predicted moving) against the 0 / 1 moving_gt, on the pixels the depth is scored on
    # (gt 10, 4 | 20: moving, moving | static): [[1, 0], [2, 0]]. On all 8 pixels it would be [[5, 0], [3, 0]].
    s = b["segmentation"]
    assert (s["pixel_acc"], s["mean_acc"]) == (pytest.approx(1 / 3), 0.5)
    assert s["iou_static"] == pytest.approx(1 / 3) and s["iou_moving"] == 0.0
    assert s["miou"] == pytest.approx(1 / 6) and s["fwiou"] == pytest.approx(1 / 9)


def test_synthetic_median_scale_mask():
    gt = row(0.0, 1e-3, 80.0, 2.0, 4.0, 30.0)
    pred = row(9.0, 9.0, 9.0, 1.0, 1.0, 3.0)
    assert synthetic_eval._median_scale(pred, gt) == 4.0         # median(2, 4, 30) / median(1, 1, 3)
    assert synthetic_eval._median_scale(pred, row(0, 0, 0, 0, 0, 0)) == 1.0
    assert synthetic_eval.DEPTH_CAP == 80.0


class _OracleNets:
    """Stands in for epc.runs.Networks on _oracle_dataset: reads the frame index from the image.

    depth: half the GT (median scaling must find 2), except pixel (0, 0), outside the Garg crop, at the
    GT itself (2x too far after scaling); flow: the GT plus (1, 0) px on occluded pixels; poses: the GT
    frame-to-frame motion with translations halved (the 5-frame ATE fits the scale)."""

    def __init__(self, seq):
        self.seq = seq

    def _frames(self, x):
        return [int(round(float(v) * 100)) for v in x[:, 0, 0, 0]]

    def depth(self, x):
        d = torch.stack([self.seq["depth"][i] * 0.5 for i in self._frames(x)])
        d[:, 0, 0, 0] *= 2
        return d

    def flows(self, a, b):
        fw = torch.stack([self.seq["flow"][i] + self.seq["occ"][i] * torch.tensor([1.0, 0.0])[:, None, None]
                          for i in self._frames(a)])
        return fw, torch.zeros_like(fw)

    def poses(self, target, prev, nxt):
        P = self.seq["poses"]
        out = []
        for i in self._frames(target):
            pair = [torch.linalg.inv(P[j]) @ P[i] for j in (i - 1, i + 1)]   # T_{i -> j}
            for T in pair:
                T[:3, 3] *= 0.5
            out.append(torch.stack(pair))
        return torch.stack(out)


def _oracle_dataset(n=7, H=8, W=12):
    P = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    for k in range(n):
        a = 0.15 * k
        P[k, :3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        P[k, :3, 3] = torch.tensor([0.3 * k * k, 0.1 * k, 1.2 * k])
    depth = torch.stack([torch.full((1, H, W), 10.0 + k) for k in range(n)])
    depth[:, 0, H - 1, W - 1] = 100.0                    # beyond 80 m: not counted
    occ = torch.zeros(n, 1, H, W)
    occ[:, 0, :, 0] = 1.0                                # column 0 occluded
    flow = torch.stack([torch.stack([torch.full((H, W), float(k)), torch.full((H, W), -1.0)]) for k in range(n)])
    seq = {"poses": P, "depth": depth, "occ": occ, "flow": flow}
    K = torch.tensor([[10.0, 0, W / 2], [0, 10.0, H / 2], [0, 0, 1.0]])
    img = [torch.full((3, H, W), k / 100) for k in range(n)]
    moving = torch.zeros(1, H, W)
    moving[0, 2, :4] = 1.0                               # one car: 3 visible pixels and an occluded one
    items = [{"target": img[i], "sources": torch.stack([img[i - 1], img[i + 1]]), "K": K, "depth_gt": depth[i],
              "flow_gt": flow[i], "occlusion_gt": occ[i], "moving_gt": moving,
              "poses": P[i - 1:i + 2], "sequence": torch.tensor(0), "frame": torch.tensor(i)} for i in range(1, n - 1)]
    return _OracleNets(seq), _Data(items, [{"poses": P}])


class _ConstantNets:
    """epc.runs.Networks' interface with nothing learned: depth 1, identity poses, zero flow."""

    def depth(self, x):
        return torch.ones(x.shape[0], 1, *x.shape[2:])

    def flows(self, a, b):
        zero = torch.zeros(a.shape[0], 2, *a.shape[2:])
        return zero, zero

    def poses(self, target, prev, nxt):
        return torch.eye(4, dtype=torch.float64).repeat(target.shape[0], 2, 1, 1)


def test_synthetic_evaluate_networks_protocol():
    nets, data = _oracle_dataset()
    r = synthetic_eval.evaluate_networks(nets, data, batch_size=2)
    # Depth: median scaling (x2), no Garg crop, 95 counted pixels; pixel (0, 0) is off by gt (= 10 + i).
    d = r["depth"]
    assert d["abs_rel"] == pytest.approx(1 / 95, rel=1e-6)
    assert d["sq_rel"] == pytest.approx(13 / 95, rel=1e-6)             # mean over i = 1..5 of (10 + i) / 95
    assert d["rmse"] == pytest.approx(13 / math.sqrt(95), rel=1e-6)
    assert d["a1"] == pytest.approx(94 / 95, rel=1e-6)
    # Flow: error 1 px on the 8 occluded pixels of 96, pooled over the 5 images.
    assert r["flow"] == pytest.approx({"epe_all": 1 / 12, "epe_noc": 0.0, "epe_occ": 1.0, "epe_moving": 0.0}, abs=1e-6)
    # Odometry: chained T_{i -> i+1}^-1 rebuild the (rotating) trajectory up to scale: ATE 0.
    assert r["odometry"]["ate_mean"] == pytest.approx(0, abs=1e-6)
    # Steps: the halved translations times the depth's scale 2 are the true steps (unscaled: ratios 0.5).
    o = r["odometry"]
    assert o["step_error_median"] == pytest.approx(0, abs=1e-5)
    assert (o["step_ratio_p10"], o["step_ratio_p90"]) == (pytest.approx(1, rel=1e-5), pytest.approx(1, rel=1e-5))
    assert set(r["segmentation"]) == {"pixel_acc", "mean_acc", "miou", "fwiou", "iou_static", "iou_moving"}
    # Unscaled, the depth is half the GT but at pixel (0, 0): abs_rel 0.5 on 94 of 95 pixels; gt / pred is 2
    # on 470 of the 475 scored pixels of the five images.
    assert d["abs_rel_unscaled"] == pytest.approx(47 / 95, rel=1e-6) and d["scale_ratio"] == 2.0
    # The car's visible pixels: the flow is exact there (above); the rigid flow (half depth and half translation:
    # the true geometry) misses the GT flow (k, -1) by what the projection says, computed here in float64.
    want = []
    for i in range(1, 6):
        P = data.sequences[0]["poses"]
        T = torch.linalg.inv(P[i + 1]) @ P[i]
        K = data.items[0]["K"].double()
        for x in (1, 2, 3):
            X = (10.0 + i) * torch.linalg.inv(K) @ torch.tensor([x, 2.0, 1.0], dtype=torch.float64)
            p = K @ (T[:3, :3] @ X + T[:3, 3])
            want.append(float(torch.linalg.norm(p[:2] / p[2] - torch.tensor([x, 2.0]) - torch.tensor([i, -1.0]))))
    assert r["rigid_flow"]["epe_moving"] == pytest.approx(sum(want) / len(want), rel=1e-4)


def test_synthetic_segmentation_rewards_the_true_depth_flow_and_pose():
    # The protocol's moving mask from the ground truth itself (both frames' depth, both flows, the true
    # T_{t->t+1}) on held-out worlds must beat the all-static mask by far; on every pixel it could not as
    # well: the sky (1000 m, carried with the camera) has ||M_d|| = the camera's step there.
    from epc.data.synthetic import SyntheticSnippets
    data = SyntheticSnippets("test", num_sequences=2, frames_per_sequence=8, height=64, width=192)
    truth, everywhere, static = (ev.ConfusionMatrix(2) for _ in range(3))
    for n in range(len(data)):
        item = data[n]
        seq, i = data.sequences[int(item["sequence"])], int(item["frame"])
        gt = item["depth_gt"][0].numpy()
        T = (torch.linalg.inv(seq["poses"][i + 1].double()) @ seq["poses"][i].double()).float()[None]
        predicted = synthetic_eval.moving_mask(item["depth_gt"][None], seq["depth"][i + 1][None],
                                               item["flow_gt"][None], seq["flow_backward"][i][None], item["K"], T)
        moving, scored = item["moving_gt"][0].numpy() > 0.5, synthetic_eval.scored_pixels(gt)
        truth.add(moving, predicted, scored)
        everywhere.add(moving, predicted)
        static.add(moving, np.zeros_like(moving), scored)
    truth, everywhere, static = truth.scores(), everywhere.scores(), static.scores()
    assert truth["miou"] > static["miou"] + 0.15 and truth["iou_1"] > 0.3       # measured 0.702 / 0.446 vs 0.483
    assert everywhere["miou"] < truth["miou"] - 0.1                              # measured 0.563
    # evaluate_networks(truth=every input) scores exactly that, whatever the networks say.
    seg = synthetic_eval.evaluate_networks(_ConstantNets(), data, truth=("depth", "pose", "flow"))["segmentation"]
    assert (seg["miou"], seg["iou_moving"]) == (pytest.approx(truth["miou"], abs=1e-12),
                                                pytest.approx(truth["iou_1"], abs=1e-12))
    learned = synthetic_eval.evaluate_networks(_ConstantNets(), data, truth=("depth", "flow"))["segmentation"]
    assert learned["miou"] < truth["miou"] - 0.1             # identity pose: every static pixel moves by the step
    # error_scale 0 moves every learned input onto its ground truth: the same scores again.
    seg = synthetic_eval.evaluate_networks(_ConstantNets(), data, error_scale=0.0)["segmentation"]
    assert (seg["miou"], seg["iou_moving"]) == (pytest.approx(truth["miou"], abs=1e-12),
                                                pytest.approx(truth["iou_1"], abs=1e-12))
    # The threshold chosen on validation worlds (here the same worlds) scores there what it scored in the
    # choice, about as well as the fixed 0.5 m or better, for each statistic.
    for statistic in synthetic_eval.SEGMENTATION_STATISTICS:
        calibrated = synthetic_eval.evaluate_networks(_ConstantNets(), data, truth=("depth", "pose", "flow"),
                                                      validation=data, statistic=statistic)["segmentation_calibrated"]
        assert calibrated["miou"] == calibrated["validation_miou"] and calibrated["miou"] > truth["miou"] - 0.02
    with pytest.raises(ValueError, match="statistic: expected one of motion, motion_over_depth, flow_residual"):
        synthetic_eval.evaluate_networks(_ConstantNets(), data, statistic="speed")
    with pytest.raises(ValueError, match=r"error_scale: expected a finite number >= 0, got -0.5"):
        synthetic_eval.evaluate_networks(_ConstantNets(), data, error_scale=-0.5)
    with pytest.raises(ValueError, match="truth: expected some of depth, pose, flow, got speed"):
        synthetic_eval.evaluate_networks(_ConstantNets(), data, truth=("speed",))


def test_calibrate_threshold_takes_the_best_miou_of_the_grid():
    motion = np.array([0.1, 0.2, 0.6, 0.9, 1.5])
    moving = np.array([False, False, True, True, False])
    # 0.15: static IoU 1/3, moving 2/4; 0.5: 2/3 and 2/3; 1.0: 2/5 and 0.
    threshold, scores = synthetic_eval.calibrate_threshold(motion, moving, (0.15, 0.5, 1.0))
    assert threshold == 0.5 and scores["miou"] == pytest.approx(2 / 3) and scores["iou_moving"] == pytest.approx(2 / 3)
    assert synthetic_eval.segmentation_at(motion, moving, 0.15)["miou"] == pytest.approx((1 / 3 + 1 / 2) / 2)
    assert synthetic_eval.segmentation_at(motion, moving, 1.0)["miou"] == pytest.approx(0.2)
    # By default the candidates are the statistic's quantiles 0.5 to 0.999.
    assert synthetic_eval.candidate_thresholds(motion, 3).tolist() == pytest.approx([0.6, 0.8994, 1.4976])


def test_toward_truth_scales_each_inputs_error():
    true_d, learned_d = torch.full((1, 1, 2, 2), 2.0), torch.full((1, 1, 2, 2), 8.0)
    # Depth geometrically (relative errors scale): halfway from 2 to 8 is 4 (linearly it would be 5).
    (half, _) = synthetic_eval.toward_truth("depth", (learned_d, learned_d), (true_d, true_d), 0.5)
    assert torch.allclose(half, torch.full_like(half, 4.0))
    true_f, learned_f = torch.zeros(1, 2, 2, 2), torch.tensor([4.0, -2.0]).view(1, 2, 1, 1).expand(1, 2, 2, 2)
    (quarter, _) = synthetic_eval.toward_truth("flow", (learned_f, learned_f), (true_f, true_f), 0.25)
    assert torch.equal(quarter, torch.tensor([1.0, -0.5]).view(1, 2, 1, 1).expand(1, 2, 2, 2))
    # Pose: a 0.4 rad error about y becomes 0.1 rad, a (2, 0, 0) m translation error 0.5 m.
    true_T = pose_vec_to_mat(torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.1, 0.0]], dtype=torch.float64))
    learned_T = pose_vec_to_mat(torch.tensor([[2.0, 0.0, 1.0, 0.0, 0.5, 0.0]], dtype=torch.float64))
    want = pose_vec_to_mat(torch.tensor([[0.5, 0.0, 1.0, 0.0, 0.2, 0.0]], dtype=torch.float64))
    assert torch.allclose(synthetic_eval.toward_truth("pose", learned_T, true_T, 0.25), want, atol=1e-12)
    with pytest.raises(ValueError, match="name: expected one of depth, pose, flow, got 'speed'"):
        synthetic_eval.toward_truth("speed", learned_T, true_T, 0.5)
