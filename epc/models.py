"""The three networks of EPC++: DepthNet (DispNet), MotionNet (SfMLearner's
PoseNet without explainability) and OptFlowNet (PWC-Net).

Every network takes a width multiplier (1.0 = the paper's channel counts) so
that small configurations train quickly on a CPU, and images whose height and
width are multiples of ``INPUT_MULTIPLE`` (8: the coarsest of the four output
scales must be an exact halving); other sizes are refused with a clear error.
OptFlowNet warps features with ``epc_ops.warp`` and correlates them with
``epc_ops.cost_volume``, so the C++ kernels are what a training step runs.
"""
from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

import epc_ops

from .config import FLOW_COSTS, INITS
from .geometry import resize_flow

INPUT_MULTIPLE = 8
NUM_SCALES = 4


def check_input_size(name: str, image: torch.Tensor, multiple: int = INPUT_MULTIPLE) -> None:
    if image.dim() != 4:
        raise ValueError(f"{name}: input must have shape (B, C, H, W), got {tuple(image.shape)}")
    H, W = image.shape[2:]
    if H % multiple or W % multiple or H < multiple or W < multiple:
        raise ValueError(
            f"{name}: input height and width must be positive multiples of {multiple} "
            f"(four output scales), got {H} x {W}; resize or crop, e.g. to "
            f"{max(multiple, H // multiple * multiple)} x {max(multiple, W // multiple * multiple)}"
        )


def scaled(channels: int, width: float) -> int:
    return max(1, int(round(channels * width)))


def _crop_like(x, ref):
    """SfMLearner's decoder crops upsampled maps to the skip connection's size."""
    return x[:, :, :ref.shape[2], :ref.shape[3]]


class ConvBlock(nn.Sequential):
    """conv -> [BatchNorm] -> activation."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1, dilation: int = 1,
                 batch_norm: bool = False, activation: nn.Module | None = None) -> None:
        layers = [nn.Conv2d(cin, cout, kernel, stride, dilation * (kernel - 1) // 2, dilation, bias=not batch_norm)]
        if batch_norm:
            layers.append(nn.BatchNorm2d(cout))
        layers.append(activation if activation is not None else nn.ReLU(inplace=True))
        super().__init__(*layers)


def he_init(net: nn.Module, negative_slope: float = 0.0) -> None:
    """Every convolution of net from He's normal (fan in, the gain of (leaky) ReLU with this
    negative slope), biases zero: it keeps the activations' scale through deep stacks of
    convolutions, where torch's default shrinks it by about 0.4 a layer."""
    for m in net.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            # A transposed convolution's weight is (in, out, k, k): torch's "fan_out" counts its inputs.
            mode = "fan_out" if isinstance(m, nn.ConvTranspose2d) else "fan_in"
            nn.init.kaiming_normal_(m.weight, a=negative_slope, mode=mode, nonlinearity="leaky_relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def _check_init(name, init):
    if init not in INITS:
        raise ValueError(f"{name}: init must be one of {INITS}, got {init!r}")


class DepthNet(nn.Module):
    """DispNet-style VGG encoder-decoder: image -> disparity at 4 scales.

    Encoder: 7 levels of two convs (kernels 7, 7, 5, 5 then 3; channels 32, 64,
    128, 256, 512, 512, 512, each level starting with stride 2). Decoder: 7
    deconvs and 7 convs with skips; from the fourth level on, the coarser
    disparity is upsampled and concatenated into the next finer level.

    Output ``disp = max_disp * sigmoid(x) + min_disp`` (default: SfMLearner's
    10 * sigmoid + 0.01, depth = 1 / disp; the paper's (0, 0.3) is
    ``max_disp=0.3, min_disp=0``). ``batch_norm``: BN on every conv (the
    paper's stereo setting). ``outputs=2``: left and right disparities from
    the left image (left-right consistency for stereo training).

    init "pytorch" (torch's default) or "he" (:func:`he_init` on every convolution but the
    disparity heads, which keep torch's: at He's scale their sigmoids start saturated, and the
    default run's stage 1 ended at abs_rel 0.389). With "he" the default run (200-step rounds)
    ends stage 1 at abs_rel 0.251 (0.258 with torch's), the run at 0.262 and mIoU 0.217 (0.258,
    0.239).

    forward(image (B, 3, H, W)) -> list of 4 disparities (B, outputs, H/2^s, W/2^s), finest first.
    """

    ENCODER = [(32, 7), (64, 5), (128, 3), (256, 3), (512, 3), (512, 3), (512, 3)]
    DECODER = [512, 512, 256, 128, 64, 32, 16]

    def __init__(self, width: float = 1.0, max_disp: float = 10.0, min_disp: float = 0.01, batch_norm: bool = False,
                 outputs: int = 1, init: str = "pytorch") -> None:
        super().__init__()
        _check_init("DepthNet", init)
        self.max_disp, self.min_disp, self.outputs = max_disp, min_disp, outputs
        enc = [scaled(c, width) for c, _ in self.ENCODER]
        dec = [scaled(c, width) for c in self.DECODER]
        self.encoder = nn.ModuleList()
        cin = 3
        for cout, (_, k) in zip(enc, self.ENCODER):
            self.encoder.append(nn.Sequential(ConvBlock(cin, cout, k, 2, batch_norm=batch_norm),
                                              ConvBlock(cout, cout, k, batch_norm=batch_norm)))
            cin = cout
        self.upconvs, self.iconvs, self.predict = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        skips = enc[:-1][::-1] + [0]  # skip channels from encoder levels 6..1, none at full resolution
        for level, cout in enumerate(dec):
            self.upconvs.append(nn.Sequential(
                nn.ConvTranspose2d(cin, cout, 3, 2, 1, output_padding=1, bias=not batch_norm),
                *( [nn.BatchNorm2d(cout)] if batch_norm else [] ), nn.ReLU(inplace=True)))
            with_disp = outputs if level >= 4 else 0   # the three finest levels get the coarser disparity
            self.iconvs.append(ConvBlock(cout + skips[level] + with_disp, cout, batch_norm=batch_norm))
            if level >= 3:
                self.predict.append(nn.Conv2d(cout, outputs, 3, 1, 1))
            cin = cout
        if init == "he":
            for part in (self.encoder, self.upconvs, self.iconvs):
                he_init(part)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        check_input_size("DepthNet", image)
        features, x = [], image
        for block in self.encoder:
            x = block(x)
            features.append(x)
        skips = features[:-1][::-1] + [None]
        disparities, disp = [], None
        for level, (upconv, iconv) in enumerate(zip(self.upconvs, self.iconvs)):
            ref = skips[level] if skips[level] is not None else image
            x = _crop_like(upconv(x), ref)
            parts = [x] + ([skips[level]] if skips[level] is not None else [])
            if level >= 4:
                parts.append(_crop_like(F.interpolate(disp, scale_factor=2, mode="bilinear", align_corners=False), ref))
            x = iconv(torch.cat(parts, 1))
            if level >= 3:
                disp = self.max_disp * torch.sigmoid(self.predict[level - 3](x)) + self.min_disp
                disparities.append(disp)
        return disparities[::-1]


class MotionNet(nn.Module):
    """SfMLearner's PoseNet without the explainability decoder.

    forward(frames (B, 3 * (1 + num_sources), H, W), the target stacked with its
    sources) -> (B, num_sources, 6) poses (tx, ty, tz, rx, ry, rz) of T_{t->s},
    the network output times 0.01. Turn them into matrices with
    :func:`epc.geometry.pose_vec_to_mat`.

    init "he" (:func:`he_init`) or "pytorch" (torch's default, which shrinks the features' std to
    0.01 at the seventh convolution on a synthetic snippet against 0.16 with He's; trained so, the
    default run's stage 1 ends at abs_rel 0.298 and ATE 0.038 against 0.258 and 0.028 with He's).
    """

    CHANNELS = [(16, 7), (32, 5), (64, 3), (128, 3), (256, 3), (256, 3), (256, 3)]

    def __init__(self, width: float = 1.0, num_sources: int = 2, init: str = "he") -> None:
        super().__init__()
        _check_init("MotionNet", init)
        self.num_sources = num_sources
        layers, cin = [], 3 * (1 + num_sources)
        for c, k in self.CHANNELS:
            layers.append(ConvBlock(cin, scaled(c, width), k, 2))
            cin = scaled(c, width)
        self.features = nn.Sequential(*layers)
        self.pose = nn.Conv2d(cin, 6 * num_sources, 1)
        if init == "he":
            he_init(self)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        check_input_size("MotionNet", frames)
        expected = 3 * (1 + self.num_sources)
        if frames.shape[1] != expected:
            raise ValueError(f"MotionNet: input must have {expected} channels (target + {self.num_sources} "
                             f"sources, RGB each), got {frames.shape[1]}")
        pose = self.pose(self.features(frames)).mean((2, 3))
        return 0.01 * pose.view(-1, self.num_sources, 6)


def _leaky(cin, cout, kernel=3, stride=1, dilation=1):
    return ConvBlock(cin, cout, kernel, stride, dilation, activation=nn.LeakyReLU(0.1, inplace=True))


class FlowDecoder(nn.Module):
    """One PWC-Net level (the official EPC / UnDepthflow decoder, lighter than
    NVlabs' fully dense one): convs of 128, 128, 96, 64, 32 channels where the
    second sees the first and every later conv (and the flow conv) sees the
    outputs of the two convs before it.

    forward(x) -> (flow (B, 2, h, w), the last conv's features)."""

    CHANNELS = [128, 128, 96, 64, 32]

    def __init__(self, cin: int, width: float) -> None:
        super().__init__()
        c = [scaled(ch, width) for ch in self.CHANNELS]
        inputs = [cin, c[0], c[0] + c[1], c[1] + c[2], c[2] + c[3]]
        self.layers = nn.ModuleList([_leaky(i, o) for i, o in zip(inputs, c)])
        self.flow = nn.Conv2d(c[3] + c[4], 2, 3, 1, 1)
        self.out_channels = c[4]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a = self.layers[0](x)
        b = self.layers[1](a)
        for layer in self.layers[2:]:
            a, b = b, layer(torch.cat([a, b], 1))
        return self.flow(torch.cat([a, b], 1)), b


def unit_features(x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Each pixel's feature vector minus its channel mean, scaled to unit length: the cost volume of
    two such maps is a cosine similarity in [-1, 1] (then divided by C), whatever a pixel's contrast."""
    x = x - x.mean(1, keepdim=True)
    return x / (x.norm(dim=1, keepdim=True) + eps)


class OptFlowNet(nn.Module):
    """PWC-Net: 6-level feature pyramid (16, 32, 64, 96, 128, 196 channels; a
    stride-2 conv and a conv per level, leaky ReLU 0.1), cost
    volume (``epc_ops.cost_volume``, d = 4, leaky ReLU after), warping of the
    second image's features by the upsampled flow (``epc_ops.warp``, in
    pixels of that level), a decoder per level 6..2 and a dilated context
    network (dilations 1, 2, 4, 8, 16, 1; channels 128, 128, 128, 96, 64, 32)
    refining level 2.

    cost "dot" is PWC-Net's (the mean over channels of f1 * f2); "cosine" correlates per-pixel unit
    features instead (:func:`unit_features`). init "he" draws every convolution from He's normal
    (fan in, gain of leaky ReLU 0.1; biases zero), as NVlabs' PyTorch PWC-Net does; "pytorch" keeps
    torch's default. The flow heads start at zero either way.

    forward(image1, image2) -> list of 4 flows F_{1->2} (B, 2, H/2^s, W/2^s) in
    pixels of that scale, finest first: levels 2..5 upsampled by 4.
    ``forward(image1, image2, both_directions=True)`` (or ``forward_both``)
    returns (F_{1->2}, F_{2->1}) sharing the two feature pyramids; image2 may
    be a list of images (a target's sources).
    """

    PYRAMID = [16, 32, 64, 96, 128, 196]
    CONTEXT = [(128, 1), (128, 2), (128, 4), (96, 8), (64, 16), (32, 1)]
    MAX_DISPLACEMENT = 4

    def __init__(self, width: float = 1.0, cost: str = "dot", init: str = "he") -> None:
        super().__init__()
        if cost not in FLOW_COSTS:
            raise ValueError(f"OptFlowNet: cost must be one of {FLOW_COSTS}, got {cost!r}")
        _check_init("OptFlowNet", init)
        self.cost = cost
        chans = [scaled(c, width) for c in self.PYRAMID]
        self.pyramid = nn.ModuleList()
        cin = 3
        for c in chans:
            self.pyramid.append(nn.Sequential(_leaky(cin, c, stride=2), _leaky(c, c)))
            cin = c
        corr = (2 * self.MAX_DISPLACEMENT + 1) ** 2
        # Decoders for levels 6, 5, 4, 3, 2: the cost volume alone at level 6, then
        # cost volume + first image's features + upsampled flow.
        self.decoders = nn.ModuleList(
            [FlowDecoder(corr + (chans[level - 1] + 2 if level < 6 else 0), width) for level in (6, 5, 4, 3, 2)])
        layers, cin = [], self.decoders[-1].out_channels + 2  # context sees (flow, decoder features)
        for c, dilation in self.CONTEXT:
            layers.append(_leaky(cin, scaled(c, width), dilation=dilation))
            cin = scaled(c, width)
        layers.append(nn.Conv2d(cin, 2, 3, 1, 1))
        self.context = nn.Sequential(*layers)
        # Zero flow at initialisation: with default init every level's random flow increment is
        # doubled by each upsampling, so an untrained PWC-Net starts worse than zero flow (synthetic
        # default run: EPE 9.6 vs 7.2). The heads still get gradients (their inputs are not zero).
        # He's initialisation keeps the activations' scale through the 10 convolutions down to level 6
        # and the 5 of each decoder; torch's default shrinks them (level-2 features' std 0.05 against
        # 0.23), and the decoders never learn to read the cost volume: trained on the rigid flow of
        # both sources for 200 steps, an OptFlowNet at torch's init stays at zero flow (EPE noc 3.78),
        # at He's it reaches 2.92, 2.25 with the cosine cost (docs/results.md, "OptFlowNet's initialisation and cost volume").
        if init == "he":
            he_init(self, 0.1)
        for head in [d.flow for d in self.decoders] + [self.context[-1]]:
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def features(self, image: torch.Tensor) -> list[torch.Tensor]:
        check_input_size("OptFlowNet", image)
        out, x = [], image
        for level in self.pyramid:
            x = level(x)
            out.append(x)
        return out  # levels 1..6

    def decode(self, feats1: Sequence[torch.Tensor], feats2: Sequence[torch.Tensor],
               size: tuple[int, int]) -> list[torch.Tensor]:
        flow, flows = None, {}
        for decoder, level in zip(self.decoders, (6, 5, 4, 3, 2)):
            f1, f2 = feats1[level - 1], feats2[level - 1]
            if flow is None:
                inputs = []
            else:
                flow = resize_flow(flow, f1.shape[2:])
                f2 = epc_ops.warp(f2, flow)[0]
                inputs = [f1, flow]
            if self.cost == "cosine":
                f1, f2 = unit_features(f1), unit_features(f2)
            corr = epc_ops.cost_volume(f1, f2, self.MAX_DISPLACEMENT)
            delta, features = decoder(torch.cat([F.leaky_relu(corr, 0.1)] + inputs, 1))
            flow = delta if flow is None else flow + delta
            if level == 2:
                flow = flow + self.context(torch.cat([flow, features], 1))
            flows[level] = flow
        H, W = size
        return [resize_flow(flows[level], (H >> s, W >> s)) for s, level in enumerate((2, 3, 4, 5))]

    def forward(self, image1: torch.Tensor, image2: torch.Tensor | Sequence[torch.Tensor], both_directions: bool = False
                ) -> list[torch.Tensor] | tuple[list[torch.Tensor], list[torch.Tensor]]:
        """image2 may be a list of S images (a target's sources): the flows to each, along the batch
        ((S*B, 2, h, w), in the order of the list). One pyramid pass over all images and one decoder
        pass over every pair and direction: the same numbers as separate calls in a quarter of the
        layer calls, which at small sizes is much of a flow step's time (docs/timings.md)."""
        others = [image2] if isinstance(image2, torch.Tensor) else list(image2)
        B, S = image1.shape[0], len(others)
        feats = self.features(torch.cat([image1, *others]))
        if not both_directions:
            return self.decode([torch.cat([f[:B]] * S) for f in feats], [f[B:] for f in feats], image1.shape[2:])
        first = [torch.cat([f[:B]] * S + [f[B:]]) for f in feats]     # (1, .., 1, 2_1, .., 2_S)
        second = [torch.cat([f[B:]] + [f[:B]] * S) for f in feats]    # (2_1, .., 2_S, 1, .., 1)
        flows = self.decode(first, second, image1.shape[2:])
        return [f[:S * B] for f in flows], [f[S * B:] for f in flows]

    def forward_both(self, image1: torch.Tensor, image2: torch.Tensor | Sequence[torch.Tensor]
                     ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        return self(image1, image2, both_directions=True)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
