"""Stereo training can learn: at DepthNet's start the stereo terms have a gradient on a rendered
stereo batch, and a few steps lower them (the default world with --stereo, and the kitti-stereo
preset's networks at KITTI's size, baseline and focal length); a disparity range whose start puts
every stereo match outside the partner image is refused before any work."""
import pytest
import torch

from epc import config as cfg
from epc import train as train_cli
from epc.data.synthetic import SyntheticSnippets
from epc.losses import stereo_terms
from epc.runs import build_networks
from epc.training import collate

def _stereo_batch(config, frames=5, items=(1, 2)):
    data = SyntheticSnippets("train", num_sequences=1, frames_per_sequence=frames, height=config.data.height,
                             width=config.data.width, stereo=True, cache_dir=None)
    return collate(data, list(items))


def _cvs(depth_net, batch):
    """(the stereo view-synthesis term of the finest scale, DepthNet's finest disparities)."""
    disp = depth_net(batch["target"])[0]
    return stereo_terms(batch["target"], batch["target_right"], disp, batch["K"], batch["baseline"])["cvs"], disp


def _cvs_and_gradient(depth_net, batch):
    """cvs and d cvs / d (left disparity) per pixel."""
    cvs, disp = _cvs(depth_net, batch)
    disp.retain_grad()
    cvs.backward()
    return float(cvs.detach()), disp.grad[:, :1]


def _train_cvs(depth_net, batch, steps, lr=1e-3):
    optimizer = torch.optim.Adam(depth_net.parameters(), lr=lr)
    for _ in range(steps):
        cvs, _ = _cvs(depth_net, batch)
        optimizer.zero_grad()
        cvs.backward()
        optimizer.step()


def _depth_net(config):
    torch.manual_seed(0)
    net = build_networks(config)["depth"].to(memory_format=torch.contiguous_format)
    return net.train()


def test_stereo_default_has_a_stereo_gradient_at_initialisation_and_learns():
    config = cfg.with_stereo(cfg.preset("default"))
    assert (config.data.stereo, config.model.max_disp, config.model.min_disp) == (True, 0.3, 0.0)
    batch = _stereo_batch(config)
    net = _depth_net(config)
    before, grad = _cvs_and_gradient(net, batch)
    assert (grad.abs() > 0).float().mean() > 0.8            # measured 0.88: all but the strip whose match leaves
    _train_cvs(net, batch, steps=8)
    after, _ = _cvs_and_gradient(net, batch)
    assert after < before - 0.02                              # measured 0.48 -> 0.41


def test_the_mono_disparity_range_gives_the_stereo_terms_no_gradient():
    # 10 sigmoid + 0.01 starts at disparity 5: a shift of 1.6 image widths, every match outside.
    config = cfg.preset("default")
    config.data.stereo = True
    _, grad = _cvs_and_gradient(_depth_net(config), _stereo_batch(config))
    assert (grad.abs() > 0).float().mean() < 0.05            # measured 0.003


def test_kitti_stereo_preset_has_a_stereo_gradient_at_kitti_size():
    config = cfg.preset("kitti-stereo")
    config.data.source = "synthetic"   # the renderer's camera: fx = 0.58 W, as KITTI's, and KITTI's 0.54 m baseline
    batch = _stereo_batch(config, frames=3, items=(0,))
    assert batch["target"].shape[-2:] == (256, 832) and float(batch["baseline"][0]) == pytest.approx(0.54)
    assert float(batch["K"][0, 0, 0]) == pytest.approx(0.58 * 832, rel=1e-5)
    cfg.check_stereo_reach(config, batch["K"][0], batch["baseline"][0], 832)
    net = _depth_net(config)
    before, grad = _cvs_and_gradient(net, batch)
    assert (grad.abs() > 0).float().mean() > 0.6     # measured 0.72: flat regions (the sky) have no image gradient
    _train_cvs(net, batch, steps=3, lr=1e-4)
    after, _ = _cvs_and_gradient(net, batch)
    assert after < before


def test_a_stereo_range_out_of_reach_is_refused_naming_the_field():
    config = cfg.preset("default")
    config.data.stereo = True
    K = torch.tensor([[0.58 * 192, 0, 96], [0, 120, 32], [0, 0, 1.0]])
    with pytest.raises(cfg.ConfigError, match=r"model.max_disp = 10, model.min_disp = 0.01: DepthNet starts at "
                                              r"disparity 5.01 1/m, a stereo shift of 301 px in a 192-px image"):
        cfg.check_stereo_reach(config, K, 0.54, 192)
    cfg.check_stereo_reach(cfg.with_stereo(config), K, 0.54, 192)   # 0.15 1/m: 9 px


def test_train_refuses_an_unreachable_stereo_range_before_any_work(tmp_path, capsys):
    out = tmp_path / "run"
    code = train_cli.main(["--stereo", "--set", "model.max_disp=10", "--set", "data.train_sequences=1",
                           "--set", "data.frames_per_sequence=5", "--set", "data.cache_dir=null",
                           "--out", str(out), "--no-progress"])
    assert code == 2
    assert "model.max_disp = 10" in capsys.readouterr().err
    assert not (out / "checkpoint.pt").exists()
