"""Algorithm 1 as configured: every stage's loss weights (the lambdas), alpha_s, learning rate and length in the
presets, the stereo weights, the optimiser, and which networks a training step changes (the
others are frozen: not one of their numbers moves)."""
import pytest
import torch

from epc import config as cfg
from epc import training as train_module
from epc.losses import LossWeights

NAMES = ["1_depth_motion", "2_flow", "3a_depth_round1", "3b_flow_round1", "3a_depth_round2", "3b_flow_round2"]
KINDS = ["depth_motion", "flow"] * 3
W = cfg.StageWeights


def _table(stages):
    return [(s.name, s.train, s.weights, s.alpha_s, s.lr, s.steps) for s in stages]


def test_algorithm1_is_the_papers_schedule():
    stages = cfg.algorithm1(11, 22, 33, 44)
    mono_depth, flow = W(dvs=1, ds=1), W(fvs=1, fs=1)
    round_depth, round_flow = W(dvs=1, ds=1, dc=0.05, mc=0.25), W(fvs=1, fs=1, fc=0.005)
    assert _table(stages) == [
        (NAMES[0], KINDS[0], mono_depth, 0.0, 2e-4, 11), (NAMES[1], KINDS[1], flow, 0.0, 2e-4, 22),
        (NAMES[2], KINDS[2], round_depth, 0.01, 2e-5, 33), (NAMES[3], KINDS[3], round_flow, 0.01, 2e-5, 44),
        (NAMES[4], KINDS[4], round_depth, 0.01, 2e-5, 33), (NAMES[5], KINDS[5], round_flow, 0.01, 2e-5, 44)]
    # Its options change exactly what they name.
    other = cfg.algorithm1(1, 2, 3, 4, rounds=1, lr=1e-3, lr_round=1e-4, fc=0.5, ds=0.2, mc=0.3)
    assert _table(other) == [(NAMES[0], KINDS[0], W(dvs=1, ds=0.2), 0.0, 1e-3, 1),
                             (NAMES[1], KINDS[1], flow, 0.0, 1e-3, 2),
                             (NAMES[2], KINDS[2], W(dvs=1, ds=0.2, dc=0.05, mc=0.3), 0.01, 1e-4, 3),
                             (NAMES[3], KINDS[3], W(fvs=1, fs=1, fc=0.5), 0.01, 1e-4, 4)]


def test_kitti_mono_preset():
    c = cfg.preset("kitti-mono")
    assert _table(c.stages) == _table(cfg.algorithm1(180_000, 100_000, 10_000, 30_000))
    assert (c.data.source, c.data.height, c.data.width, c.data.batch_size, c.data.stereo) == ("kitti", 256, 832, 4, False)
    assert (c.model.depth_width, c.model.motion_width, c.model.flow_width) == (1.0, 1.0, 1.0)
    assert c.reprojection == "inside_mean" and c.fc_region == "occluded" and c.flow_scales is None
    assert c.stereo_weights == cfg.StereoWeights(cvs=4.0, cs=10.0, lr=1.0)


def test_kitti_stereo_preset():
    c = cfg.preset("kitti-stereo")
    depth, flow = W(dvs=1, ds=1), W(fvs=1, fs=1)
    expected = [(NAMES[0], KINDS[0], W(dvs=2.5, ds=1), 0.0, 2e-4, 145_000), (NAMES[1], KINDS[1], flow, 0.0, 2e-4, 100_000)]
    for r in (1, 2):
        expected += [(f"3a_depth_round{r}", "depth_motion", W(dvs=2.5, ds=1, dc=0.05, mc=0.25), 0.01, 2e-5, 10_000),
                     (f"3b_flow_round{r}", "flow", W(fvs=1, fs=1, fc=0.02), 0.01, 2e-5, 30_000)]
    assert depth != expected[0][2]
    assert _table(c.stages) == expected
    assert (c.data.source, c.data.height, c.data.width, c.data.batch_size, c.data.stereo) == ("kitti", 256, 832, 4, True)
    assert (c.model.depth_width, c.model.motion_width, c.model.flow_width) == (1.0, 1.0, 1.0)
    assert c.reprojection == "inside_mean" and c.fc_region == "occluded" and c.flow_scales is None
    assert c.stereo_weights == cfg.StereoWeights(cvs=4.0, cs=10.0, lr=1.0)


def _default_stages(steps):
    # Algorithm 1 shortened, with its documented departures: lambda_ds 0.01, lambda_mc 0, and every flow
    # stage at lr 2e-3; lambda_fc is the paper's 0.005.
    s1, s2, s3a, s3b = steps
    return [(NAMES[0], KINDS[0], W(dvs=1, ds=0.01), 0.0, 2e-4, s1),
            (NAMES[1], KINDS[1], W(fvs=1, fs=1), 0.0, 2e-3, s2),
            (NAMES[2], KINDS[2], W(dvs=1, ds=0.01, dc=0.05), 0.01, 2e-5, s3a),
            (NAMES[3], KINDS[3], W(fvs=1, fs=1, fc=0.005), 0.01, 2e-3, s3b),
            (NAMES[4], KINDS[4], W(dvs=1, ds=0.01, dc=0.05), 0.01, 2e-5, s3a),
            (NAMES[5], KINDS[5], W(fvs=1, fs=1, fc=0.005), 0.01, 2e-3, s3b)]


def test_default_preset_as_configured():
    c = cfg.preset("default")
    assert _table(c.stages) == _default_stages((2200, 2000, 70, 500))
    assert c.reprojection == "min" and c.fc_region == "occluded" and c.flow_scales == 1
    assert c.stereo_weights == cfg.StereoWeights(cvs=4.0, cs=0.1, lr=1.0) and c.data.batch_size == 4
    stereo = cfg.with_stereo(cfg.preset("default"))
    assert (stereo.data.stereo, stereo.model.max_disp, stereo.model.min_disp) == (True, 0.3, 0.0)


def test_synthetic_long_preset_is_the_default_run_longer():
    c, default = cfg.preset("synthetic-long"), cfg.preset("default")
    assert _table(c.stages) == _default_stages((8_000, 4_000, 500, 1_000))
    assert (c.data, c.model, c.reprojection, c.fc_region) == (default.data, default.model, default.reprojection,
                                                              default.fc_region)
    assert c.curve_every == 500 and c.checkpoint_every == 500


def test_algorithm1_rounds_flow_learning_rate_defaults_to_the_rounds():
    assert [s.lr for s in cfg.algorithm1(1, 1, 1, 1)] == [2e-4, 2e-4, 2e-5, 2e-5, 2e-5, 2e-5]
    assert [s.lr for s in cfg.algorithm1(1, 1, 1, 1, lr_flow_round=1e-4)] == [2e-4, 2e-4, 2e-5, 1e-4, 2e-5, 1e-4]


def test_loss_weights_default_to_the_paper_stereo_weights():
    w = LossWeights()
    assert (w.dvs, w.fvs, w.ds, w.fs, w.dc, w.mc, w.fc, w.cvs, w.cs, w.lr) == (1, 0, 1, 0, 0, 0, 0, 4, 10, 1)


@pytest.mark.parametrize("index", range(6))
def test_stage_weights_add_the_stereo_terms_to_depth_stages_only(index):
    c = cfg.preset("kitti-stereo")
    c.stereo_weights = cfg.StereoWeights(cvs=3.0, cs=7.0, lr=0.5)
    stage = c.stages[index]
    w = train_module.stage_weights(stage, c)
    assert W(w.dvs, w.fvs, w.ds, w.fs, w.dc, w.mc, w.fc) == stage.weights
    assert (w.cvs, w.cs, w.lr) == ((3.0, 7.0, 0.5) if stage.train == "depth_motion" else (0, 0, 0))


# ------------------------------------------------------------------ one step: who learns, who is frozen

def _tiny():
    c = cfg.preset("default")
    c.data = cfg.DataConfig(height=32, width=64, batch_size=2, train_sequences=1, test_sequences=1,
                            frames_per_sequence=6, cache_dir=None)
    c.model = cfg.ModelConfig(depth_width=1 / 16, motion_width=1 / 8, flow_width=1 / 8)
    c.threads = 1
    return c


@pytest.fixture(scope="module")
def tiny_batch():
    c = _tiny()
    train_set = train_module.build_datasets(c)[0]
    return train_module.collate(train_set, [0, 1])


def test_make_optimizer_is_adam_over_exactly_the_trained_networks():
    c = _tiny()
    nets = train_module.build_networks(c)
    for stage in c.stages[:2]:
        trainable = train_module.stage_networks(nets, stage)
        optimizer = train_module.make_optimizer(nets, trainable, stage)
        assert isinstance(optimizer, torch.optim.Adam) and len(optimizer.param_groups) == 1
        group = optimizer.param_groups[0]
        assert group["betas"] == (0.9, 0.999) and group["lr"] == stage.lr
        assert group["eps"] == 1e-8 and group["weight_decay"] == 0
        expected = {id(p) for n in trainable for p in nets[n].parameters()}
        assert {id(p) for p in group["params"]} == expected
        assert trainable == (["depth", "motion"] if stage.train == "depth_motion" else ["flow"])


@pytest.mark.parametrize("index", [2, 3])   # the rounds: every network and term runs
def test_a_step_changes_the_trained_networks_by_adams_first_step_and_nothing_else(index, tiny_batch):
    c = _tiny()
    torch.manual_seed(0)
    nets = train_module.build_networks(c)
    with torch.no_grad():   # the flow heads start at zero: give the flow some shape so that every term acts
        for head in [d.flow for d in nets["flow"].decoders] + [nets["flow"].context[-1]]:
            head.weight.normal_(0, 0.05)
    stage = c.stages[index]
    trainable = train_module.stage_networks(nets, stage)
    for name, net in nets.items():
        assert net.training == (name in trainable)
        assert all(p.requires_grad == (name in trainable) for p in net.parameters())
    before = {n: {k: v.clone() for k, v in net.state_dict().items()} for n, net in nets.items()}
    optimizer = train_module.make_optimizer(nets, trainable, stage)
    total, terms, bad = train_module.train_step(nets, nets, trainable, optimizer, tiny_batch, stage, c, 0)
    assert torch.isfinite(total) and not bad
    for name, net in nets.items():
        if name not in trainable:
            for k, v in net.state_dict().items():
                assert torch.equal(v, before[name][k]), (stage.name, name, k)
            assert all(p.grad is None for p in net.parameters())
            continue
        moved = 0
        for k, p in net.named_parameters():
            # Adam's first update: -lr * g / (|g| + eps) (both moments are bias-corrected to g and g^2).
            step = -stage.lr * p.grad / (p.grad.abs() + 1e-8)
            torch.testing.assert_close(p.detach(), before[name][k] + step, rtol=3e-7, atol=1e-3 * stage.lr)
            moved += int((p.grad != 0).any())
        assert moved == len(list(net.parameters())), (stage.name, name)
