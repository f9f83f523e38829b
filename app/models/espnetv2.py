"""ESPNetv2 for segmentation (Mehta et al., CVPR 2019, arXiv 1811.11431), rebuilt from the paper.

EESP units (grouped 1x1 reduce, depth-wise dilated branches with hierarchical feature fusion, grouped
1x1 expand), strided units with an average-pool branch and an input-image shortcut, and the
bottom-up decoder of efficient pyramid pooling blocks. Names follow the published checkpoints so that
they load with ``strict=True``; BatchNorm uses PyTorch's default eps (1e-5).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F

#: Channels per level for each published width scale (level1 .. level4).
SCALE_CHANNELS: dict[float, tuple[int, int, int, int]] = {
    0.5: (16, 32, 64, 128),
    1.0: (32, 64, 128, 256),
    1.25: (32, 80, 160, 320),
    1.5: (32, 96, 192, 384),
    2.0: (32, 128, 256, 512),
}
_REPEATS = (3, 7)  # EESP units at level 3 and level 4
_RECEPTIVE_LIMIT = (13, 11, 9, 7)  # largest effective kernel per spatial level
_BRANCHES = 4
_REINF = 3  # channels of the input-image shortcut


class CBR(nn.Module):
    """conv (no bias) + BN + PReLU, keys ``conv``/``bn``/``act``."""

    def __init__(self, c_in: int, c_out: int, k: int, stride: int = 1, groups: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, k, stride=stride, padding=(k - 1) // 2, bias=False, groups=groups)
        self.bn = nn.BatchNorm2d(c_out)
        self.act = nn.PReLU(c_out)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.bn(self.conv(x)))


class CB(nn.Module):
    """conv (no bias) + BN, keys ``conv``/``bn``."""

    def __init__(self, c_in: int, c_out: int, k: int, groups: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, k, padding=(k - 1) // 2, bias=False, groups=groups)
        self.bn = nn.BatchNorm2d(c_out)

    def forward(self, x: Tensor) -> Tensor:
        return self.bn(self.conv(x))


class BR(nn.Module):
    """BN + PReLU, keys ``bn``/``act``."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.bn = nn.BatchNorm2d(c)
        self.act = nn.PReLU(c)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.bn(x))


class DWConv(nn.Module):
    """Depth-wise dilated 3x3 conv, key ``conv``."""

    def __init__(self, c: int, stride: int, dilation: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c, c, 3, stride=stride, padding=dilation, dilation=dilation, groups=c, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)


def _dilations(k: int, r_lim: int) -> list[int]:
    """Dilation per branch: effective kernels 3, 5, 7, ... capped at ``r_lim`` (then 3), sorted."""
    sizes = sorted(s if s <= r_lim else 3 for s in (3 + 2 * i for i in range(k)))
    return [(s - 1) // 2 for s in sizes]


class EESP(nn.Module):
    """Extremely efficient spatial pyramid unit: reduce, split, transform, merge."""

    def __init__(
        self,
        c_in: int,
        c_out: int,
        stride: int = 1,
        k: int = _BRANCHES,
        r_lim: int = 7,
        downsample_avg: bool = False,
    ) -> None:
        super().__init__()
        n = c_out // k
        if n * k != c_out:
            raise ValueError(f"EESP needs c_out divisible by k, got {c_out} and {k}")
        self.stride = stride
        self.downsample_avg = downsample_avg
        self.proj_1x1 = CBR(c_in, n, 1, groups=k)
        self.spp_dw = nn.ModuleList(DWConv(n, stride, d) for d in _dilations(k, r_lim))
        self.conv_1x1_exp = CB(c_out, c_out, 1, groups=k)
        self.br_after_cat = BR(c_out)
        self.module_act = nn.PReLU(c_out)

    def forward(self, x: Tensor) -> Tensor:
        r = self.proj_1x1(x)
        outs = [self.spp_dw[0](r)]
        for branch in list(self.spp_dw)[1:]:
            outs.append(branch(r) + outs[-1])  # hierarchical feature fusion
        y = self.conv_1x1_exp(self.br_after_cat(torch.cat(outs, 1)))
        if self.stride == 2 and self.downsample_avg:
            return y
        if y.shape == x.shape:
            y = y + x
        return self.module_act(y)


class DownSampler(nn.Module):
    """Strided EESP concatenated with an average-pooled copy, plus a shortcut from the input image."""

    def __init__(self, c_in: int, c_out: int, r_lim: int) -> None:
        super().__init__()
        self.eesp = EESP(c_in, c_out - c_in, stride=2, r_lim=r_lim, downsample_avg=True)
        self.avg = nn.AvgPool2d(3, stride=2, padding=1)
        self.inp_reinf = nn.Sequential(CBR(_REINF, _REINF, 3), CB(_REINF, c_out, 1))
        self.act = nn.PReLU(c_out)

    def forward(self, x: Tensor, image: Tensor) -> Tensor:
        avg = self.avg(x)
        out = torch.cat([avg, self.eesp(x)], 1)
        while image.shape[2] != avg.shape[2]:  # pool the image down to this level
            image = F.avg_pool2d(image, 3, stride=2, padding=1)
        return self.act(out + self.inp_reinf(image))


class EESPNetBase(nn.Module):
    """The ESPNetv2 backbone up to level 4 (the ImageNet head and level 5 are not part of it)."""

    def __init__(self, scale: float) -> None:
        super().__init__()
        if scale not in SCALE_CHANNELS:
            raise ValueError(f"ESPNetv2 scale {scale} is not published; choose one of {sorted(SCALE_CHANNELS)}")
        c = SCALE_CHANNELS[scale]
        self.channels = c
        self.level1 = CBR(3, c[0], 3, stride=2)
        self.level2_0 = DownSampler(c[0], c[1], r_lim=_RECEPTIVE_LIMIT[0])
        self.level3_0 = DownSampler(c[1], c[2], r_lim=_RECEPTIVE_LIMIT[1])
        self.level3 = nn.ModuleList(EESP(c[2], c[2], r_lim=_RECEPTIVE_LIMIT[2]) for _ in range(_REPEATS[0]))
        self.level4_0 = DownSampler(c[2], c[3], r_lim=_RECEPTIVE_LIMIT[2])
        self.level4 = nn.ModuleList(EESP(c[3], c[3], r_lim=_RECEPTIVE_LIMIT[3]) for _ in range(_REPEATS[1]))


class CBRSeq(nn.Module):
    """conv + BN + PReLU held in a Sequential named ``cbr`` (the decoder's naming)."""

    def __init__(self, c_in: int, c_out: int, k: int, groups: int = 1) -> None:
        super().__init__()
        self.cbr = nn.Sequential(
            nn.Conv2d(c_in, c_out, k, padding=(k - 1) // 2, bias=False, groups=groups),
            nn.BatchNorm2d(c_out),
            nn.PReLU(c_out),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.cbr(x)


class BRSeq(nn.Module):
    """BN + PReLU held in a Sequential named ``br``."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.br = nn.Sequential(nn.BatchNorm2d(c), nn.PReLU(c))

    def forward(self, x: Tensor) -> Tensor:
        return self.br(x)


class ChannelShuffle(nn.Module):
    def __init__(self, groups: int) -> None:
        super().__init__()
        self.groups = groups

    def forward(self, x: Tensor) -> Tensor:
        n, c, h, w = x.shape
        return x.view(n, self.groups, c // self.groups, h, w).transpose(1, 2).reshape(n, c, h, w)


class EfficientPyramidPool(nn.Module):
    """Project, depth-wise convs at five scales (2, 1.5, 1, 0.5, 0.1), shuffle, merge."""

    scales = (2.0, 1.5, 1.0, 0.5, 0.1)

    def __init__(self, c_in: int, c_proj: int, c_out: int, last_br: bool = True) -> None:
        super().__init__()
        self.projection_layer = CBRSeq(c_in, c_proj, 1)
        self.stages = nn.ModuleList(
            nn.Conv2d(c_proj, c_proj, 3, padding=1, bias=False, groups=c_proj) for _ in self.scales
        )
        s = len(self.scales)
        self.merge_layer = nn.Sequential(
            BRSeq(c_proj * s),
            ChannelShuffle(s),
            CBRSeq(c_proj * s, c_proj, 3, groups=c_proj),
            nn.Conv2d(c_proj, c_out, 1, bias=not last_br),
        )
        self.last_br = last_br
        if last_br:
            self.br = BRSeq(c_out)

    def forward(self, x: Tensor) -> Tensor:
        x = self.projection_layer(x)
        h, w = x.shape[2:]
        outs = []
        for scale, stage in zip(self.scales, self.stages, strict=True):
            hs, ws = max(5, math.ceil(h * scale)), max(5, math.ceil(w * scale))
            if scale < 1.0:
                y = F.interpolate(
                    stage(F.adaptive_avg_pool2d(x, (hs, ws))), (h, w), mode="bilinear", align_corners=True
                )
            elif scale > 1.0:
                y = F.adaptive_avg_pool2d(
                    stage(F.interpolate(x, (hs, ws), mode="bilinear", align_corners=True)), (h, w)
                )
            else:
                y = stage(x)
            outs.append(y)
        y = self.merge_layer(torch.cat(outs, 1))
        return self.br(y) if self.last_br else y


class EfficientPWConv(nn.Module):
    """Encoder skip: grouped 3x3 CBR gated by a global channel attention (sigmoid of a pooled 1x1 conv)."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.wt_layer = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(c_in, c_out, 1, bias=False), nn.Sigmoid())
        self.expansion_layer = CBRSeq(c_in, c_out, 3, groups=math.gcd(c_in, c_out))

    def forward(self, x: Tensor) -> Tensor:
        return self.expansion_layer(x) * self.wt_layer(x)


class ESPNetv2Seg(nn.Module):
    """ESPNetv2 segmentation network; logits at the input resolution (H, W multiples of 32).

    Args:
        scale: width scale (0.5, 1.0, 1.25, 1.5, 2.0).
        classes: number of outputs (20 for the Cityscapes checkpoints).
        feature_level: which encoder output ``forward_with_features`` returns (3 or 4).
    """

    stride = 32

    def __init__(self, scale: float, classes: int, feature_level: int = 4) -> None:
        super().__init__()
        self.base_net = EESPNetBase(scale)
        c = self.base_net.channels
        base_dec = 16  # the Cityscapes and PASCAL decoders
        dec = (4 * base_dec, 3 * base_dec, 2 * base_dec, classes)
        proj = min(classes // 2, base_dec)
        self.feature_level = feature_level
        self.bu_dec_l1 = EfficientPyramidPool(c[3], proj, dec[0])
        self.bu_dec_l2 = EfficientPyramidPool(dec[0], proj, dec[1])
        self.bu_dec_l3 = EfficientPyramidPool(dec[1], proj, dec[2])
        self.bu_dec_l4 = EfficientPyramidPool(dec[2], proj, dec[3], last_br=False)
        self.merge_enc_dec_l2 = EfficientPWConv(c[2], dec[0])
        self.merge_enc_dec_l3 = EfficientPWConv(c[1], dec[1])
        self.merge_enc_dec_l4 = EfficientPWConv(c[0], dec[2])
        self.bu_br_l2 = nn.Sequential(nn.BatchNorm2d(dec[0]), nn.PReLU(dec[0]))
        self.bu_br_l3 = nn.Sequential(nn.BatchNorm2d(dec[1]), nn.PReLU(dec[1]))
        self.bu_br_l4 = nn.Sequential(nn.BatchNorm2d(dec[2]), nn.PReLU(dec[2]))

    @staticmethod
    def _up(x: Tensor) -> Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)

    def forward_with_features(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(N, 3, H, W) -> logits (N, K, H, W), encoder features (level 3 at 1/8 or level 4 at 1/16)."""
        b = self.base_net
        l1 = b.level1(x)
        l2 = b.level2_0(l1, x)
        l3 = b.level3_0(l2, x)
        for layer in b.level3:
            l3 = layer(l3)
        l4 = b.level4_0(l3, x)
        for layer in b.level4:
            l4 = layer(l4)
        y = self._up(self.bu_dec_l1(l4))
        y = self.bu_dec_l2(self.bu_br_l2(self.merge_enc_dec_l2(l3) + y))
        y = self._up(y)
        y = self.bu_dec_l3(self.bu_br_l3(self.merge_enc_dec_l3(l2) + y))
        y = self._up(y)
        y = self.bu_dec_l4(self.bu_br_l4(self.merge_enc_dec_l4(l1) + y))
        logits = F.interpolate(y, size=x.shape[2:], mode="bilinear", align_corners=True)
        return logits, (l4 if self.feature_level == 4 else l3)

    def forward(self, x: Tensor) -> Tensor:
        return self.forward_with_features(x)[0]
