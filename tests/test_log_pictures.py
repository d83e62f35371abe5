"""TensorBoard's pictures do not change what trains: log_pictures draws with the networks in eval
mode (a stereo DepthNet's batch-norm statistics untouched, even on one 32 x 64 image) and gives
every network back its mode."""
import torch

from test_train import tiny_config

from epc import config as cfg
from epc.data.synthetic import intrinsics
from epc.runs import build_networks
from epc.training import log_pictures


class Pictures:
    def __init__(self):
        self.tags = []

    def add_image(self, tag, image, step):
        assert torch.isfinite(torch.as_tensor(image, dtype=torch.float64)).all(), tag
        self.tags.append(tag)


def test_pictures_leave_batch_norm_and_modes_as_they_were():
    nets = build_networks(cfg.with_stereo(tiny_config()))
    nets["depth"].train()
    nets["motion"].train()
    nets["flow"].eval()
    before = {k: v.clone() for k, v in nets["depth"].state_dict().items() if "running" in k}
    assert before   # the stereo DepthNet has batch norm
    g = torch.Generator().manual_seed(0)
    batch = {"target": torch.rand(2, 3, 32, 64, generator=g), "sources": torch.rand(2, 2, 3, 32, 64, generator=g),
             "K": intrinsics(32, 64)[None].repeat(2, 1, 1)}
    writer = Pictures()
    log_pictures(writer, nets, batch, 7)
    after = nets["depth"].state_dict()
    assert all(torch.equal(v, after[k]) for k, v in before.items())
    assert (nets["depth"].training, nets["motion"].training, nets["flow"].training) == (True, True, False)
    assert writer.tags == ["input", "depth", "flow", "visibility", "moving_mask"]
