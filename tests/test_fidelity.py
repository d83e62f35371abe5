"""The KITTI path trains what the paper trains: every sample's own stereo baseline, the Eigen/Zhou
training split by default, the paper's disparity range in the presets, one moving threshold per
protocol, the in-view mask of the depth view synthesis with flow, and refusals of mixed settings."""
import os
import shutil

import cv2
import numpy as np
import pytest
import torch

import epc_ops
from epc import config as cfg
from epc import losses, metrics, runs, train, training
from epc.data.kitti import split_path

DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data")
CALIB = os.path.join(DATA, "kitti_raw_2011_09_26_calib", "2011_09_26")


# ------------------------------------------------------------------ stereo: each sample's own sign

def _stereo_batch(signs, f=20.0, b=0.5, Z=2.0, H=16, W=48):
    """Perfect stereo pairs of a textured plane at depth Z: a target whose partner sits at x = +b
    (a left camera, sign +1) sees it shifted left by f b / Z; a right-camera target (sign -1)
    sees its left partner shifted right."""
    xs = torch.arange(W, dtype=torch.float64)
    ys = torch.arange(H, dtype=torch.float64)[:, None]

    def image(x):   # smooth in x, so bilinear sampling is nearly exact
        return torch.stack([0.5 + 0.4 * torch.sin(0.45 * x + 0.3 * ys), 0.5 + 0.3 * torch.cos(0.25 * x - 0.4 * ys),
                            0.5 + 0.2 * torch.sin(0.6 * x) * torch.cos(0.5 * ys)])

    shift = f * b / Z
    target = torch.stack([image(xs + 0 * ys) for _ in signs])
    partner = torch.stack([image(xs + s * shift + 0 * ys) for s in signs])
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=torch.float64).expand(len(signs), 3, 3)
    disp = [torch.full((len(signs), 2, H, W), 1 / Z, dtype=torch.float64)]
    return {"target": target, "target_right": partner, "K": K,
            "baseline": torch.tensor([s * b for s in signs], dtype=torch.float64),
            "sources": torch.stack([target, target], 1)}, disp


def _stereo_cvs(batch, disp):
    config = cfg.preset("default")
    config.data.stereo = True
    stage = config.stages[0]
    weights = losses.LossWeights(dvs=0, ds=0, cvs=1, cs=0, lr=0)
    _, terms = training.stage_losses(batch, stage, config, weights, disp, None, None, None, None)
    return float(terms.cvs)


def test_a_mixed_sign_stereo_batch_is_trained_with_each_samples_own_baseline():
    mixed = _stereo_cvs(*_stereo_batch([+1, -1]))
    alone = [_stereo_cvs(*_stereo_batch([s])) for s in (+1, -1)]
    # Each pair is perfect with its own sign (what is left is the image border's SSIM windows), and
    # the mixed batch costs what its two samples cost alone (the masked mean pools their pixels).
    assert max(alone) < 0.02
    assert mixed == pytest.approx(sum(alone) / 2, rel=0.02)
    # With the first sample's sign for both, the right-camera target warps the wrong way: the cost
    # of a 10-pixel misregistration.
    batch, disp = _stereo_batch([+1, -1])
    batch["baseline"] = torch.full_like(batch["baseline"], 0.5)
    assert _stereo_cvs(batch, disp) > 10 * mixed


def test_stereo_transform_takes_one_baseline_per_sample():
    from epc.geometry import stereo_transform
    T = stereo_transform(torch.tensor([0.5, -0.25]), 2, torch.float64)
    assert T[:, 0, 3].tolist() == [-0.5, 0.25]
    assert torch.equal(T[:, :3, :3], torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    assert stereo_transform(0.5, 3)[:, 0, 3].tolist() == [-0.5] * 3
    with pytest.raises(ValueError, match=r"baseline must be a number or a \(2,\) tensor"):
        stereo_transform(torch.tensor([0.5, 0.5, 0.5]), 2)


# ------------------------------------------------------------------ the KITTI training split

TRAIN_DATE = "2011_09_26"
TEST_DRIVE = "2011_09_26_drive_0002_sync"      # one of the 28 Eigen test drives


def _static_frame_outside_test_drives():
    """(drive, frame) of SfMLearner's static list, in a 2011_09_26 drive outside the test drives,
    whose next frame is not static."""
    test = {ln.strip() for ln in open(split_path("eigen", "test_scenes.txt")) if ln.strip()}
    static = set()
    for ln in open(split_path("eigen", "static_frames.txt")):
        date, drive, frame = ln.split()
        static.add((drive, int(frame)))
    for drive, frame in sorted(static):
        if drive.startswith(TRAIN_DATE) and drive.replace("_sync", "") not in test and (drive, frame + 1) not in static:
            return drive, frame
    raise AssertionError("no usable static frame in the shipped list")


@pytest.fixture
def fake_raw(tmp_path):
    """A KITTI raw root: a training drive with a static frame (targets n, n+1) and an Eigen test
    drive (target 1), camera 2 only, tiny images, the real 2011_09_26 calibration."""
    if not os.path.isdir(CALIB):
        pytest.skip(f"{CALIB} is absent (CI has ../shared/data)")
    root = tmp_path / "raw"
    os.makedirs(root / TRAIN_DATE)
    for fn in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        shutil.copy(os.path.join(CALIB, fn), root / TRAIN_DATE)
    drive, n = _static_frame_outside_test_drives()
    for d, frames in ((drive, range(n - 1, n + 3)), (TEST_DRIVE, range(0, 3))):
        folder = root / TRAIN_DATE / d / "image_02" / "data"
        os.makedirs(folder)
        for k in frames:
            assert cv2.imwrite(str(folder / f"{k:010d}.png"), np.full((24, 80, 3), 7 * k % 256, np.uint8))
    return root, drive, n


def _kitti_config(root, **data):
    config = cfg.preset("kitti-mono")
    config.data.root = str(root)
    for k, v in data.items():
        setattr(config.data, k, v)
    return cfg.validate(config)


def test_kitti_presets_train_on_the_eigen_zhou_split_by_default(fake_raw):
    root, drive, n = fake_raw
    config = _kitti_config(root)
    assert (config.data.split, config.data.split_file, config.data.allow_test_drives) == ("eigen_zhou", None, False)
    dataset, held_out = runs.build_datasets(config)
    # The static frame n is removed, the test drive left out: only target n + 1 of the training drive.
    assert dataset.names == [f"{TRAIN_DATE}/{drive}/image_02/data/{n + 1:010d}.png"]
    assert dataset.static_removed >= 1 and held_out is None


def test_a_training_set_with_eigen_test_frames_is_refused_unless_asked_for(fake_raw, tmp_path):
    root, drive, n = fake_raw
    with pytest.raises(ValueError, match=r"1 frame\(s\) of 1 Eigen test drive.*2011_09_26_drive_0002.*allow_test_drives"):
        runs.build_datasets(_kitti_config(root, split="all"))
    allowed, _ = runs.build_datasets(_kitti_config(root, split="all", allow_test_drives=True))
    assert len(allowed) == 3 and f"{TRAIN_DATE}/{TEST_DRIVE}/image_02/data/0000000001.png" in allowed.names
    # A split file naming a test-drive frame is refused too, whatever data.split says.
    listed = tmp_path / "train.txt"
    listed.write_text(f"{TRAIN_DATE}/{TEST_DRIVE}/image_02/data/0000000001.png\n")
    with pytest.raises(ValueError, match="Eigen test drive"):
        runs.build_datasets(_kitti_config(root, split="all", split_file=str(listed)))


def test_the_split_must_be_known():
    config = cfg.preset("kitti-mono")
    config.data.root, config.data.split = "/nowhere", "zhou"
    with pytest.raises(ValueError, match=r"data.split must be one of \('eigen_zhou', 'all'\), got 'zhou'"):
        cfg.validate(config)


# ------------------------------------------------------------------ presets

def test_kitti_presets_bound_disparity_to_the_papers_range():
    for name in ("kitti-mono", "kitti-stereo"):
        m = cfg.preset(name).model
        assert (m.max_disp, m.min_disp) == (0.3, 0.0)
        config = cfg.preset(name)
        config.model.depth_width = 1 / 16
        depth = runs.build_networks(config)["depth"].eval()
        with torch.no_grad():
            disp = depth(torch.rand(1, 3, 64, 64))[0]
        assert disp.min() > 0 and disp.max() < 0.3
        assert (depth.max_disp, depth.min_disp) == (0.3, 0.0)
    default = cfg.preset("default").model
    assert (default.max_disp, default.min_disp) == (10.0, 0.01)   # SfMLearner's range, a listed departure


def test_stereo_flag_on_the_mono_preset_is_refused(capsys):
    with pytest.raises(SystemExit) as exit_info:
        train.main(["--preset", "kitti-mono", "--stereo", "--data-root", "/nowhere"])
    assert exit_info.value.code == 2
    assert "use --preset kitti-stereo" in capsys.readouterr().err


# ------------------------------------------------------------------ depth view synthesis with flow

def test_depth_view_synthesis_with_flow_masks_matches_outside_the_source():
    # A fronto-parallel plane at Z = 5 and a camera moving (0.75, 0.25, 0): every rigid match is
    # (1.5, 0.5) px away, so target columns 10, 11 of 12 and row 7 of 8 sample outside the source. The flow
    # agrees with the rigid motion (M_d = 0, S = 0) and the backward flow is zero (V = 1): the
    # mask V (1 - S) is 1 everywhere and only the in-view test removes those two columns.
    H, W, Z = 8, 12, 5.0
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")

    def image(x, y):
        return torch.stack([0.5 + 0.4 * torch.sin(0.5 * x + 0.3 * y), 0.5 + 0.3 * torch.cos(0.3 * x - 0.6 * y),
                            0.5 + 0.2 * torch.sin(0.7 * y)])[None]

    target, source = image(xs, ys), image(xs - 1.5, ys - 0.5)   # the source sees the target's texture moved
    K = torch.tensor([[[10.0, 0, 5.5], [0, 10.0, 3.5], [0, 0, 1]]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, 0, 3], T[0, 1, 3] = 0.75, 0.25
    disp = [torch.full((1, 1, H, W), 1 / Z, dtype=torch.float64)]
    flow_ts = [torch.stack([torch.full((1, H, W), 1.5, dtype=torch.float64), torch.full((1, H, W), 0.5, dtype=torch.float64)], 1)]
    flow_st = [torch.zeros(1, 2, H, W, dtype=torch.float64)]
    weights = losses.LossWeights(dvs=1, ds=0)
    _, terms = losses.snippet_losses(target, [source], disp, [disp], [flow_ts], [flow_st], [T], K, weights, alpha_s=0.01)
    # Independent: the reference warp and structural cost, the in-view columns counted by hand.
    shifted = epc_ops.reference.warp(source, flow_ts[0])[0]
    cost = epc_ops.reference.structural_cost(target, shifted)
    expected = cost[..., :7, :10].mean()
    torch.testing.assert_close(terms.dvs, expected, rtol=1e-8, atol=0)   # masked_mean's eps: 1.4e-9 relative
    assert float(cost.mean()) > 2 * float(expected)   # the unmasked mean, out-of-view pixels included


# ------------------------------------------------------------------ moving thresholds

def test_one_moving_threshold_per_protocol():
    assert metrics.KITTI_MOVING_THRESHOLD == 3.0          # the paper's ||M_d|| > 3
    assert metrics.SYNTHETIC_MOVING_THRESHOLD == 0.5      # metres a frame
    from epc import eval as eval_cli
    from epc.protocols.synthetic import PROTOCOL
    args = eval_cli.build_parser().parse_args(["segmentation", "--gt", "g", "--checkpoint", "c"])
    assert args.moving_threshold == 3.0 and args.threshold == 0.5
    assert PROTOCOL["moving_threshold"] == 0.5 and "0.5 m" in PROTOCOL["segmentation"]


def test_parsed_motion_marks_moving_pixels_by_the_norm_of_m_d():
    from epc.hmp import ParsedMotion
    dynamic = torch.tensor([[2.0, 0.0, 0.0], [2.0, 2.0, 1.0], [0.0, 0.0, 3.5]]).T.reshape(1, 3, 1, 3)
    z = torch.zeros(1, 1, 1, 3)
    parsed = ParsedMotion(z, z, z.expand(1, 3, 1, 3), dynamic, z.expand(1, 2, 1, 3), z, z)
    # norms 2, 3, 3.5: ||M_d|| > 3 marks only the last (a squared norm, 4 > 3, would mark the first too).
    assert parsed.moving(3.0).flatten().tolist() == [0.0, 0.0, 1.0]
