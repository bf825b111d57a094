"""Typed configuration of the network."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Activation = Literal["mish", "relu"]


@dataclass(frozen=True)
class CFNetConfig:
    """Hyper-parameters that change the computed function but never the parameter layout.

    Attributes:
        max_disparity: search range at full resolution, in pixels. Must be a positive multiple of 32
            (the fused 1/8, 1/16, 1/32 volumes need D/8 divisible by 4). 256 in every reference script.
        activation: "mish" (the released models) or "relu" (the first phase of the paper's switch
            training). Both share one state_dict layout.
    """

    max_disparity: int = 256
    activation: Activation = "mish"

    def __post_init__(self) -> None:
        if self.max_disparity <= 0 or self.max_disparity % 32 != 0:
            raise ValueError(f"max_disparity must be a positive multiple of 32, got {self.max_disparity}")
        if self.activation not in ("mish", "relu"):
            raise ValueError(f"activation must be 'mish' or 'relu', got {self.activation!r}")

    # Cascade sample counts of the reference (sample_count_s3 = 14, sample_count_s2 = 10): the
    # number of interior hypotheses; floor(lo) and ceil(hi) are added, giving 16 and 12 planes.
    @property
    def samples_s3(self) -> int:
        return 14

    @property
    def samples_s2(self) -> int:
        return 10

    @property
    def num_groups(self) -> int:
        return 40

    @property
    def concat_channels(self) -> int:
        return 12
