"""Siamese pyramid feature extractor of CFNet (ARCHITECTURE.md §3)."""

from __future__ import annotations

import torch
from torch import nn

from model.config import Activation
from model.layers import BasicBlock, PyramidPooling, convbn, feature_head, make_act


class FeatureExtraction(nn.Module):
    """Encoder of residual blocks, size-dependent SPP, U-Net decoder and the feature heads.

    Input: B×3×H×W normalised image, H and W multiples of 32 and ≥ 64.
    Output dict (scale relative to the input):
        gw2 80@1/2, gw3 160@1/4, gw4 160@1/8, gw5 320@1/16, gw6 320@1/32,
        concat_feature2 6@1/2, concat_feature3..6 12@1/4..1/32.
    """

    def __init__(self, activation: Activation, concat_channels: int = 12) -> None:
        super().__init__()
        a = activation
        self.firstconv = nn.Sequential(
            convbn(3, 32, 3, 2, 1),
            make_act(a),
            convbn(32, 32, 3, 1, 1),
            make_act(a),
            convbn(32, 32, 3, 1, 1),
            make_act(a),
        )
        self.layer2 = nn.Sequential(BasicBlock(32, 64, 1, a))
        self.layer3 = nn.Sequential(BasicBlock(64, 128, 2, a))
        self.layer4 = nn.Sequential(BasicBlock(128, 192, 2, a))
        self.layer5 = nn.Sequential(BasicBlock(192, 256, 2, a))
        self.layer6 = nn.Sequential(BasicBlock(256, 512, 2, a))
        self.pyramid_pooling = PyramidPooling(512, a)

        def up(cin: int, cout: int) -> nn.Sequential:
            # nearest ×2, then conv-bn-act (keys "1.0.*")
            return nn.Sequential(nn.Upsample(scale_factor=2, mode="nearest"), convbn(cin, cout, 3, 1, 1), make_act(a))

        def iconv(cin: int, cout: int) -> nn.Sequential:
            return nn.Sequential(convbn(cin, cout, 3, 1, 1), make_act(a))

        self.upconv6 = up(512, 256)
        self.iconv5 = iconv(512, 256)
        self.upconv5 = up(256, 192)
        self.iconv4 = iconv(384, 192)
        self.upconv4 = up(192, 128)
        self.iconv3 = iconv(256, 128)
        self.upconv3 = up(128, 64)
        self.iconv2 = iconv(128, 64)

        self.gw2 = feature_head(64, 80, 80, a)
        self.gw3 = feature_head(128, 160, 160, a)
        self.gw4 = feature_head(192, 160, 160, a)
        self.gw5 = feature_head(256, 320, 320, a)
        self.gw6 = feature_head(512, 320, 320, a)

        half = concat_channels // 2
        self.concat2 = feature_head(64, 32, half, a)
        self.concat3 = feature_head(128, 128, concat_channels, a)
        self.concat4 = feature_head(192, 128, concat_channels, a)
        self.concat5 = feature_head(256, 128, concat_channels, a)
        self.concat6 = feature_head(512, 128, concat_channels, a)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        x = self.firstconv(x)  # 32@1/2
        l2 = self.layer2(x)  # 64@1/2
        l3 = self.layer3(l2)  # 128@1/4
        l4 = self.layer4(l3)  # 192@1/8
        l5 = self.layer5(l4)  # 256@1/16
        l6 = self.pyramid_pooling(self.layer6(l5))  # 512@1/32

        # Decoder: the skip connection comes first in every concatenation.
        dec5 = self.iconv5(torch.cat((l5, self.upconv6(l6)), dim=1))  # 256@1/16
        dec4 = self.iconv4(torch.cat((l4, self.upconv5(dec5)), dim=1))  # 192@1/8
        dec3 = self.iconv3(torch.cat((l3, self.upconv4(dec4)), dim=1))  # 128@1/4
        dec2 = self.iconv2(torch.cat((l2, self.upconv3(dec3)), dim=1))  # 64@1/2

        return {
            "gw2": self.gw2(dec2),
            "gw3": self.gw3(dec3),
            "gw4": self.gw4(dec4),
            "gw5": self.gw5(dec5),
            "gw6": self.gw6(l6),
            "concat_feature2": self.concat2(dec2),
            "concat_feature3": self.concat3(dec3),
            "concat_feature4": self.concat4(dec4),
            "concat_feature5": self.concat5(dec5),
            "concat_feature6": self.concat6(l6),
        }
