"""ESPNet (Mehta et al., ECCV 2018, arXiv 1803.06815), p=2, q=8, rebuilt from the paper.

Module and parameter names follow the published checkpoints so that they load with ``strict=True``.
Every BatchNorm uses eps=1e-3 and every activation is a per-channel PReLU, as in those checkpoints.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

_EPS = 1e-3


class ConvBNAct(nn.Module):
    """conv (no bias) + BN + PReLU ("CBR"), "same" padding."""

    def __init__(self, c_in: int, c_out: int, k: int, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, k, stride=stride, padding=(k - 1) // 2, bias=False)
        self.bn = nn.BatchNorm2d(c_out, eps=_EPS)
        self.act = nn.PReLU(c_out)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.bn(self.conv(x)))


class BNAct(nn.Module):
    """BN + PReLU ("BR")."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.bn = nn.BatchNorm2d(c, eps=_EPS)
        self.act = nn.PReLU(c)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.bn(x))


class Conv(nn.Module):
    """A bare conv (no BN), optionally dilated, "same" padding."""

    def __init__(self, c_in: int, c_out: int, k: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        pad = (k - 1) // 2 * dilation
        self.conv = nn.Conv2d(c_in, c_out, k, stride=stride, padding=pad, dilation=dilation, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)


class ESPBlock(nn.Module):
    """Efficient spatial pyramid: reduce, five dilated branches (1, 2, 4, 8, 16), hierarchical sums.

    ``strided``: a 3x3 stride-2 reduction, BN and PReLU applied separately (keys ``bn``, ``act``).
    Otherwise a 1x1 reduction, an optional identity residual, then a BR module (keys ``bn.bn``, ``bn.act``).
    """

    def __init__(self, c_in: int, c_out: int, strided: bool = False, residual: bool = True) -> None:
        super().__init__()
        n = c_out // 5
        n1 = c_out - 4 * n
        self.strided = strided
        self.residual = residual and not strided
        self.c1 = Conv(c_in, n, 3, stride=2) if strided else Conv(c_in, n, 1)
        self.d1 = Conv(n, n1, 3, dilation=1)
        self.d2 = Conv(n, n, 3, dilation=2)
        self.d4 = Conv(n, n, 3, dilation=4)
        self.d8 = Conv(n, n, 3, dilation=8)
        self.d16 = Conv(n, n, 3, dilation=16)
        self.bn: nn.Module
        if strided:
            self.bn = nn.BatchNorm2d(c_out, eps=_EPS)
            self.act = nn.PReLU(c_out)
        else:
            self.bn = BNAct(c_out)

    def forward(self, x: Tensor) -> Tensor:
        r = self.c1(x)
        a1 = self.d2(r)
        a2 = a1 + self.d4(r)
        a3 = a2 + self.d8(r)
        a4 = a3 + self.d16(r)
        out = torch.cat([self.d1(r), a1, a2, a3, a4], 1)
        if self.strided:
            return self.act(self.bn(out))
        if self.residual:
            out = x + out
        return self.bn(out)


class _AvgPyramid(nn.Module):
    """The input image average-pooled ``times`` times (3x3, stride 2, pad 1); no weights."""

    def __init__(self, times: int) -> None:
        super().__init__()
        self.pools = nn.ModuleList(nn.AvgPool2d(3, stride=2, padding=1) for _ in range(times))

    def forward(self, x: Tensor) -> Tensor:
        for p in self.pools:
            x = p(x)
        return x


class ESPNetEncoder(nn.Module):
    """ESPNet-C encoder, p=2, q=8, with a 1x1 classifier at 1/8 resolution."""

    def __init__(self, classes: int, p: int = 2, q: int = 8) -> None:
        super().__init__()
        self.level1 = ConvBNAct(3, 16, 3, stride=2)
        self.sample1 = _AvgPyramid(1)
        self.sample2 = _AvgPyramid(2)
        self.b1 = BNAct(16 + 3)
        self.level2_0 = ESPBlock(16 + 3, 64, strided=True)
        self.level2 = nn.ModuleList(ESPBlock(64, 64) for _ in range(p))
        self.b2 = BNAct(128 + 3)
        self.level3_0 = ESPBlock(128 + 3, 128, strided=True)
        self.level3 = nn.ModuleList(ESPBlock(128, 128) for _ in range(q))
        self.b3 = BNAct(256)
        self.classifier = Conv(256, classes, 1)


class ESPNet(nn.Module):
    """ESPNet with its light decoder; full-resolution logits. H and W must be multiples of 8.

    Args:
        classes: number of outputs (12 for CamVid, 20 for Cityscapes).
        skip_from_b1: the last fusion conv takes the b1 output (16+3 channels, the CamVid checkpoint)
            instead of the level1 output (16 channels, the Cityscapes checkpoint).
    """

    stride = 8

    def __init__(self, classes: int, skip_from_b1: bool) -> None:
        super().__init__()
        self.skip_from_b1 = skip_from_b1
        self.encoder = ESPNetEncoder(classes)
        self.level3_C = Conv(128 + 3, classes, 1)
        self.br = nn.BatchNorm2d(classes, eps=_EPS)
        self.conv = ConvBNAct(classes + (19 if skip_from_b1 else 16), classes, 3)
        self.up_l3 = nn.Sequential(nn.ConvTranspose2d(classes, classes, 2, stride=2, bias=False))
        self.combine_l2_l3 = nn.Sequential(BNAct(2 * classes), ESPBlock(2 * classes, classes, residual=False))
        self.up_l2 = nn.Sequential(nn.ConvTranspose2d(classes, classes, 2, stride=2, bias=False), BNAct(classes))
        self.classifier = nn.ConvTranspose2d(classes, classes, 2, stride=2, bias=False)

    def forward_with_features(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(N, 3, H, W) -> logits (N, K, H, W) and the encoder's b3 features (N, 256, H/8, W/8)."""
        e = self.encoder
        out0 = e.level1(x)
        b1 = e.b1(torch.cat([out0, e.sample1(x)], 1))
        out1_0 = e.level2_0(b1)
        out1 = out1_0
        for layer in e.level2:
            out1 = layer(out1)
        b2 = e.b2(torch.cat([out1, out1_0, e.sample2(x)], 1))
        out2_0 = e.level3_0(b2)
        out2 = out2_0
        for layer in e.level3:
            out2 = layer(out2)
        b3 = e.b3(torch.cat([out2_0, out2], 1))
        up3 = self.up_l3(self.br(e.classifier(b3)))
        comb = self.up_l2(self.combine_l2_l3(torch.cat([self.level3_C(b2), up3], 1)))
        skip = b1 if self.skip_from_b1 else out0
        logits = self.classifier(self.conv(torch.cat([comb, skip], 1)))
        return logits, b3

    def forward(self, x: Tensor) -> Tensor:
        return self.forward_with_features(x)[0]
