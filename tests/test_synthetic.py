import pytest
import torch

import epc_ops
from epc.data.synthetic import render as synthetic  # the renderer reads RENDER_THREADS
from epc.data.synthetic import SyntheticSnippets, render_sequence
from epc.geometry import invert_transform

H, W, N = 64, 208, 5


@pytest.fixture(scope="module")
def seq():
    return render_sequence(3, N, H, W)


def test_layout_and_ranges(seq):
    assert seq["images"].shape == (N, 3, H, W) and seq["images_right"].shape == (N, 3, H, W)
    assert seq["depth"].shape == (N, 1, H, W) and seq["poses"].shape == (N, 4, 4)
    assert seq["flow_forward"].shape == (N - 1, 2, H, W) == seq["flow_backward"].shape
    assert seq["occlusion"].shape == (N - 1, 1, H, W) and seq["moving_mask"].shape == (N, 1, H, W)
    assert 0 <= seq["images"].min() and seq["images"].max() <= 1
    assert seq["depth"].min() > 1.0 and float(seq["baseline"]) == pytest.approx(0.54)
    assert seq["moving_mask"].sum() > 0, "moving cars should be in view"
    steps = (seq["poses"][1:, :3, 3] - seq["poses"][:-1, :3, 3]).norm(dim=1)
    assert steps.min() >= 0.5 - 1e-4 and steps.max() <= 1.5 + 1e-4


def test_deterministic_for_a_seed():
    a, b, c = render_sequence(5, 2, 32, 64), render_sequence(5, 2, 32, 64), render_sequence(6, 2, 32, 64)
    for key in a:
        assert torch.equal(a[key], b[key])
    assert not torch.equal(a["images"], c["images"])


def test_deterministic_whatever_the_thread_count(monkeypatch):
    # Frames render on RENDER_THREADS threads; the result must not depend on it (nor on the
    # order the threads finish), and torch's thread setting must be restored afterwards.
    threads = torch.get_num_threads()
    runs = []
    for n in (1, 2, 2):
        monkeypatch.setattr(synthetic, "RENDER_THREADS", n)
        runs.append(render_sequence(11, 4, 40, 96, supersampling=2, stereo=True))
        assert torch.get_num_threads() == threads
    for run in runs[1:]:
        for key in runs[0]:
            assert torch.equal(runs[0][key], run[key]), key


def _pair_transform(seq, i):
    # T_{i -> i+1}: camera i to camera i+1 coordinates.
    return (invert_transform(seq["poses"][i + 1:i + 2]) @ seq["poses"][i:i + 1])


def test_rigid_flow_of_the_ground_truth_matches_the_flow_on_static_pixels(seq):
    for i in range(N - 1):
        rigid, _ = epc_ops.rigid_flow(seq["depth"][i:i + 1], seq["K"][None], _pair_transform(seq, i))
        static = seq["moving_mask"][i:i + 1] == 0
        err = (rigid - seq["flow_forward"][i:i + 1]).abs().amax(1, keepdim=True)[static]
        assert err.max() < 2e-2, float(err.max())
        moving = seq["moving_mask"][i:i + 1] > 0
        if moving.any():   # moving cars do not follow the camera's rigid flow
            assert (rigid - seq["flow_forward"][i:i + 1]).abs().amax(1, keepdim=True)[moving].mean() > 0.05


def test_warping_the_next_frame_reproduces_visible_pixels(seq):
    errs_visible, errs_occluded = [], []
    for i in range(N - 1):
        warped, valid = epc_ops.warp(seq["images"][i + 1:i + 2], seq["flow_forward"][i:i + 1])
        err = (warped - seq["images"][i:i + 1]).abs().mean(1, keepdim=True)
        visible = seq["occlusion"][i:i + 1] == 0
        errs_visible.append(err[visible])
        errs_occluded.append(err[~visible & (valid > 0)])
    visible, occluded = torch.cat(errs_visible).mean(), torch.cat(errs_occluded).mean()
    print(f"photometric error: visible {visible:.4f}, occluded {occluded:.4f}")
    assert visible < 0.03 and visible < 0.5 * occluded


def test_visibility_of_the_backward_flow_agrees_with_the_occlusion_map(seq):
    agree = []
    for i in range(N - 1):
        vis = epc_ops.visibility(seq["flow_backward"][i:i + 1]) > 0.5
        agree.append((vis == (seq["occlusion"][i:i + 1] == 0)).float().mean())
    agreement = torch.stack(agree).mean()
    print(f"visibility vs 1 - occlusion agreement: {agreement:.3f}")
    assert agreement > 0.9


def test_cache_round_trip(tmp_path):
    a = render_sequence(7, 2, 32, 64, cache_dir=str(tmp_path))
    files = list(tmp_path.glob("synthetic_*.npz"))
    assert len(files) == 1
    b = render_sequence(7, 2, 32, 64, cache_dir=str(tmp_path))
    for key in a:
        assert torch.equal(a[key], b[key])
    render_sequence(7, 2, 32, 64, cache_dir=str(tmp_path), num_moving_cars=1)
    assert len(list(tmp_path.glob("synthetic_*.npz"))) == 2   # another parameter, another key


def test_snippets_dataset_layout_and_disjoint_splits():
    train = SyntheticSnippets("train", num_sequences=1, frames_per_sequence=4, height=32, width=64, stereo=True)
    test = SyntheticSnippets("test", num_sequences=1, frames_per_sequence=4, height=32, width=64)
    assert len(train) == 2
    item = train[0]
    assert item["target"].shape == (3, 32, 64) and item["sources"].shape == (2, 3, 32, 64)
    assert item["target_right"].shape == (3, 32, 64) and item["K"].shape == (3, 3)
    assert item["depth_gt"].shape == (1, 32, 64) and item["flow_gt"].shape == (2, 32, 64)
    assert item["poses"].shape == (3, 4, 4)
    assert torch.equal(item["sources"][1], train.sequences[0]["images"][2])
    assert not torch.equal(train[0]["target"], test[0]["target"])
    with pytest.raises(ValueError, match="split"):
        SyntheticSnippets("val")


def test_bad_arguments():
    with pytest.raises(ValueError, match="num_frames"):
        render_sequence(0, 1, 32, 64)
    with pytest.raises(ValueError, match="image size"):
        render_sequence(0, 2, 4, 64)


def test_flow_statistics_are_relative_to_the_width_over_valid_pixels():
    from epc.data.synthetic.dataset import flow_statistics
    flow = torch.zeros(1, 2, 2, 10, dtype=torch.float64)
    flow[0, 0, 0], flow[0, 1, 0] = 3.0, 4.0          # first row: |f| = 5 px = half the width
    valid = torch.zeros(1, 1, 2, 10, dtype=torch.bool)
    valid[0, 0, 0] = True
    assert flow_statistics(flow, valid) == {"flow_mean_per_width": 0.5, "flow_median_per_width": 0.5,
                                            "flow_p90_per_width": 0.5}
    everything = flow_statistics(flow)
    assert everything["flow_mean_per_width"] == pytest.approx(0.25)


def test_world_statistics_count_occluded_and_moving_pixels(tmp_path):
    from epc.data.synthetic.dataset import world_statistics
    ds = SyntheticSnippets("train", 1, 4, 32, 64, cache_dir=str(tmp_path))
    stats = world_statistics(ds)
    seq = ds.sequences[0]
    assert stats["moving_fraction"] == pytest.approx(float(seq["moving_mask"][1:3].float().mean()))
    assert stats["occluded_fraction"] == pytest.approx(float((seq["occlusion"][1:3] > 0.5).float().mean()))
    assert 0 < stats["flow_median_per_width"] < stats["flow_p90_per_width"]
