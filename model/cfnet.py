"""CFNet: cascade and fused cost volume network, as the authors' released code computes it.

Two forward contracts:
  * :meth:`CFNet.infer` (eval): final, 1/4-stage and 1/8-stage disparities *and* their
    uncertainties, as a typed :class:`model.maps.StereoMaps` of tensors;
  * :meth:`CFNet.forward_train` (train): the nine outputs the reference loss supervises;
    :meth:`CFNet.forward_train_with_distributions` returns the same nine plus the two cascade
    stages' distributions over their hypothesis planes (:class:`TrainOutput`), for losses that
    supervise the distribution itself (``model.losses.subpixel_loss``).
``forward`` keeps the reference's own contract (nine-list in train mode, ``([d2], [d3], [d4])`` in
eval) so code written for the authors' model keeps working.

Stage naming follows the code (ARCHITECTURE.md §1): s4 = 1/8, s3 = 1/4, s2 = 1/2.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from model import cost_volume as cv
from model.config import CFNetConfig
from model.feature import FeatureExtraction
from model.layers import Hourglass3d, HourglassUp, Mish, conv3d_pair, output_head
from model.maps import StereoMaps


@dataclass(frozen=True)
class StageDistribution:
    """A cascade stage's distribution over its hypothesis planes, on the stage's own grid (training).

    Attributes:
        logits: B×N×h×w scores of the stage's last head; ``softmax(logits, dim=1)`` is the
            distribution whose expectation over ``planes`` is the stage's disparity (no negation).
            In the autograd graph of the forward that made it.
        planes: B×N×h×w hypothesis disparities in pixels of the stage's grid (full-resolution px
            divided by ``scale``): integers, non-decreasing along N, possibly repeated, no gradient.
        scale: full-resolution px per grid px: 2 for s2 (h×w = H/2×W/2, N = samples_s2 + 2 = 12),
            4 for s3 (H/4×W/4, N = samples_s3 + 2 = 16). The stage's full-resolution output is
            ``_to_full(Σ_n p_n·planes_n, scale, (H, W))``: bilinear, align_corners=True.
    """

    logits: torch.Tensor
    planes: torch.Tensor
    scale: int

    @property
    def prob(self) -> torch.Tensor:
        """B×N×h×w softmax probabilities over the planes (sum 1 along dim 1)."""
        return F.softmax(self.logits, dim=1)


@dataclass(frozen=True)
class TrainOutput:
    """:meth:`CFNet.forward_train_with_distributions`: the nine outputs and two stage distributions.

    Attributes:
        disparities: the nine B×H×W full-resolution disparities (px) of :meth:`CFNet.forward_train`,
            the same tensors in the same order.
        s3: the 1/4 stage's final head over its 16 planes (the distribution behind ``disparities[5]``).
        s2: the 1/2 stage's final head over its 12 planes (behind ``disparities[8]``, the final output).
        uncertainty: B×H×W px, the final output's uncertainty exactly as :meth:`CFNet.infer` gives
            it (the std of ``s2``'s distribution, full resolution), for losses that weigh pixels
            by the network's own confidence (:mod:`model.adapt`).
    """

    disparities: list[torch.Tensor]
    s3: StageDistribution
    s2: StageDistribution
    uncertainty: torch.Tensor


@dataclass
class _Cascade:
    """One cascade stage's results on its own grid (all B×1×h×w except samples/logits B×N×h×w)."""

    disparity: torch.Tensor
    std: torch.Tensor
    samples: torch.Tensor
    logits: torch.Tensor
    cost0: torch.Tensor
    out1: torch.Tensor


def _to_full(x: torch.Tensor, scale: int, size: tuple[int, int]) -> torch.Tensor:
    """B×1×h×w stage-grid values → B×H×W full-resolution pixels (×scale, bilinear, align_corners=True)."""
    return F.interpolate(x * scale, list(size), mode="bilinear", align_corners=True).squeeze(1)


class CFNet(nn.Module):
    """The reference CFNet (``CFNet(maxdisp)`` of ``models/cfnet.py``), parameter names included.

    Inputs of every forward: left, right B×3×H×W ImageNet-normalised, H and W multiples of 32
    and at least 64. Its ``state_dict`` equals ``state_dict_manifest.json`` key for key.
    """

    def __init__(self, config: CFNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or CFNetConfig()
        a = self.config.activation
        g, cc = self.config.num_groups, self.config.concat_channels

        # Learned range scalars (the paper's α and β). Root parameters come first in the state_dict.
        self.gamma_s3 = nn.Parameter(torch.zeros(1))
        self.beta_s3 = nn.Parameter(torch.zeros(1))
        self.gamma_s2 = nn.Parameter(torch.zeros(1))
        self.beta_s2 = nn.Parameter(torch.zeros(1))

        self.feature_extraction = FeatureExtraction(a, cc)

        # s4: per-scale preprocessing of the dense volumes (gwc 40 + concat 24 = 64 channels).
        self.dres0 = conv3d_pair(g + 2 * cc, 32, a, final_act=True)
        self.dres1 = conv3d_pair(32, 32, a, final_act=False)
        self.dres0_5 = conv3d_pair(g + 2 * cc, 64, a, final_act=True)
        self.dres1_5 = conv3d_pair(64, 64, a, final_act=False)
        self.dres0_6 = conv3d_pair(g + 2 * cc, 64, a, final_act=True)
        self.dres1_6 = conv3d_pair(64, 64, a, final_act=False)
        self.combine1 = HourglassUp(32, a)
        self.dres3 = Hourglass3d(32, a)

        # s3 (1/4): 65 = 40 gwc + 24 concat + 1 hypothesis channel.
        self.confidence0_s3 = conv3d_pair(g + 2 * cc + 1, 32, a, final_act=True)
        self.confidence1_s3 = conv3d_pair(32, 32, a, final_act=False)
        self.confidence2_s3 = Hourglass3d(32, a)
        self.confidence3_s3 = Hourglass3d(32, a)

        # s2 (1/2): 33 = 20 gwc + 12 concat + 1.
        self.confidence0_s2 = conv3d_pair(g // 2 + cc + 1, 16, a, final_act=True)
        self.confidence1_s2 = conv3d_pair(16, 16, a, final_act=False)
        self.confidence2_s2 = Hourglass3d(16, a)
        self.confidence3_s2 = Hourglass3d(16, a)

        # Output heads; classif0/1 and the *0/*mid heads only run in training.
        self.confidence_classif0_s3 = output_head(32, a)
        self.confidence_classif1_s3 = output_head(32, a)
        self.confidence_classifmid_s3 = output_head(32, a)
        self.confidence_classif0_s2 = output_head(16, a)
        self.confidence_classif1_s2 = output_head(16, a)
        self.confidence_classifmid_s2 = output_head(16, a)
        self.classif0 = output_head(32, a)
        self.classif1 = output_head(32, a)
        self.classif2 = output_head(32, a)

        # Run the siamese extractor once on both images (set by model.fast for inference; the
        # reference makes two calls, which is what training and the exact path do).
        self.batch_siamese = False
        # Build the volumes and the SPP from operations that an exporter traces with symbolic sizes
        # (see set_export_friendly); off by default: the reference op sequence.
        self.export_friendly = False
        # Builds the cascade volumes; None: the reference op order (cost_volume.build_cascade_volume).
        # model.fast sets a channels-last builder with the same values for inference.
        self.cascade_volume: Callable[..., torch.Tensor] | None = None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """The reference initialisation: He (fan-out) normal for Conv2d/3d, BN 1/0, scalars 0.

        ConvTranspose3d is not a Conv3d subclass and keeps PyTorch's default init, as in the reference.
        """
        for m in self.modules():
            if isinstance(m, nn.Conv2d | nn.Conv3d):
                n = math.prod(m.kernel_size) * m.out_channels
                nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / n))
            elif isinstance(m, nn.BatchNorm2d | nn.BatchNorm3d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        for p in (self.gamma_s3, self.beta_s3, self.gamma_s2, self.beta_s2):
            nn.init.zeros_(p)

    def set_export_friendly(self, enabled: bool = True) -> None:
        """Switch to the exporter-friendly forms of the dense volumes, the warp and the SPP.

        Same function (the volumes are the same values, the SPP pools by reshape + mean, Mish is
        written with one exponential), built from operations whose shapes follow the input
        symbolically, so that ``torch.export`` traces one graph for every batch and size.
        model.export uses it; inference and training need not.
        """
        self.export_friendly = enabled
        self.feature_extraction.pyramid_pooling.export_friendly = enabled
        for m in self.modules():
            if isinstance(m, Mish):
                m.one_exp = enabled

    # ------------------------------------------------------------------ stages

    @staticmethod
    def check_input(left: torch.Tensor, right: torch.Tensor) -> None:
        """Raise ValueError unless left/right are equal B×3×H×W with H, W multiples of 32, ≥ 64."""
        if left.dim() != 4 or left.shape[1] != 3 or left.shape != right.shape:
            raise ValueError(f"expected two equal B×3×H×W tensors, got {tuple(left.shape)} and {tuple(right.shape)}")
        # No int(): under torch.export these are symbolic sizes declared as multiples of 32 ≥ 64,
        # for which both tests are decided without specialising the graph to one size.
        h, w = left.shape[2], left.shape[3]
        if h % 32 or w % 32 or h < 64 or w < 64:
            raise ValueError(f"H and W must be multiples of 32 and at least 64, got {h}×{w}")

    def _stage_s4(
        self, fl: dict[str, torch.Tensor], fr: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Fused dense volumes at 1/8, 1/16, 1/32 → (cost0_4, out1_4, logits, d̂ B×1×h×w, σ B×1×h×w)."""
        D, g = self.config.max_disparity, self.config.num_groups
        volumes = []
        gwc_volume = cv.build_gwc_volume_gather if self.export_friendly else cv.build_gwc_volume
        concat_volume = cv.build_concat_volume_gather if self.export_friendly else cv.build_concat_volume
        for k, scale in ((4, 8), (5, 16), (6, 32)):
            gwc = gwc_volume(fl[f"gw{k}"], fr[f"gw{k}"], D // scale, g)
            cat = concat_volume(fl[f"concat_feature{k}"], fr[f"concat_feature{k}"], D // scale)
            volumes.append(torch.cat((gwc, cat), 1))  # B×64×D/s×H/s×W/s, gwc first
        cost0_4 = self.dres0(volumes[0])
        cost0_4 = self.dres1(cost0_4) + cost0_4
        cost0_5 = self.dres0_5(volumes[1])
        cost0_5 = self.dres1_5(cost0_5) + cost0_5
        cost0_6 = self.dres0_6(volumes[2])
        cost0_6 = self.dres1_6(cost0_6) + cost0_6
        out1_4 = self.combine1(cost0_4, cost0_5, cost0_6)
        out2_4 = self.dres3(out1_4)

        logits = self.classif2(out2_4).squeeze(1)  # B×D/8×h×w scores; softmax without negation
        prob = F.softmax(logits, dim=1)
        disp = cv.disparity_regression(prob, D // 8).unsqueeze(1)
        disp_cur = disp.detach()
        std = cv.disparity_variance(prob, D // 8, disp_cur).sqrt()
        return cost0_4, out1_4, logits, disp, std

    def _cascade(
        self,
        prev_disp: torch.Tensor,
        prev_std: torch.Tensor,
        gamma: torch.Tensor,
        beta: torch.Tensor,
        fl: dict[str, torch.Tensor],
        fr: dict[str, torch.Tensor],
        level: int,
        size: tuple[int, int],
    ) -> _Cascade:
        """One cascade stage at 1/2^level (level 2 = s3, level 1 = s2) on a grid of ``size``."""
        if level == 2:
            n, groups = self.config.samples_s3, self.config.num_groups
            pre, res, hg1, hg2 = self.confidence0_s3, self.confidence1_s3, self.confidence2_s3, self.confidence3_s3
            head = self.confidence_classif1_s3
        else:
            n, groups = self.config.samples_s2, self.config.num_groups // 2
            pre, res, hg1, hg2 = self.confidence0_s2, self.confidence1_s2, self.confidence2_s2, self.confidence3_s2
            head = self.confidence_classif1_s2
        lo, hi = cv.search_bounds(prev_disp, prev_std, gamma, beta)
        hi = F.interpolate(hi * 2, list(size), mode="bilinear", align_corners=True)
        lo = F.interpolate(lo * 2, list(size), mode="bilinear", align_corners=True)
        lo, hi = cv.generate_search_range(n + 1, lo, hi, self.config.max_disparity // (2**level) - 1)
        samples = cv.disparity_samples(lo, hi, n)  # B×(n+2)×h×w integer planes
        k = level + 1  # feature names count from 1 at full resolution: gw3 is 1/4, gw2 is 1/2
        feats = (fl[f"gw{k}"], fr[f"gw{k}"], fl[f"concat_feature{k}"], fr[f"concat_feature{k}"], samples, groups)
        if self.cascade_volume is not None:
            volume = self.cascade_volume(*feats)
        else:
            volume = cv.build_cascade_volume(*feats, gather=self.export_friendly)
        cost0 = pre(volume)
        cost0 = res(cost0) + cost0
        out1 = hg1(cost0)
        out2 = hg2(out1)
        logits = head(out2).squeeze(1)  # B×(n+2)×h×w
        prob = F.softmax(logits, dim=1)
        disp = cv.regression_over_samples(prob, samples)
        std = cv.variance_over_samples(prob, samples, disp.detach()).sqrt()
        return _Cascade(disp, std, samples, logits, cost0, out1)

    def _features(
        self, left: torch.Tensor, right: torch.Tensor
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        self.check_input(left, right)
        if self.batch_siamese:
            # One call on [left; right] (2B images): bigger convs run faster; eval-mode BN makes the
            # two halves independent, so only the summation order can differ from two calls.
            both = self.feature_extraction(torch.cat((left, right), 0))
            b = left.shape[0]
            return {k: v[:b] for k, v in both.items()}, {k: v[b:] for k, v in both.items()}
        return self.feature_extraction(left), self.feature_extraction(right)

    def _stages(
        self, left: torch.Tensor, right: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, _Cascade, _Cascade]:
        """Features, the fused 1/8 stage and both cascades, shared by both contracts.

        Returns (cost0_4, out1_4, d̂_s4, σ_s4, s3, s2); each stage's range comes from the previous
        stage's detached disparity and its standard deviation.
        """
        H, W = left.shape[2], left.shape[3]  # symbolic under torch.export
        fl, fr = self._features(left, right)
        cost0_4, out1_4, _, d4, s4 = self._stage_s4(fl, fr)
        st3 = self._cascade(d4.detach(), s4, self.gamma_s3, self.beta_s3, fl, fr, 2, (H // 4, W // 4))
        st2 = self._cascade(st3.disparity.detach(), st3.std, self.gamma_s2, self.beta_s2, fl, fr, 1, (H // 2, W // 2))
        return cost0_4, out1_4, d4, s4, st3, st2

    # ------------------------------------------------------------------ contracts

    def infer(self, left: torch.Tensor, right: torch.Tensor) -> StereoMaps[torch.Tensor]:
        """Eval forward. left, right: B×3×H×W normalised → six B×H×W float32 maps at the input
        resolution, in full-resolution px (:class:`~model.maps.StereoMaps`; ``uncertainty*`` is the
        standard deviation of the stage's disparity distribution, sqrt(Σ p·(d − d̂)²), scaled and
        resized exactly like the stage's disparity).

        Runs only what the eval outputs need (the training-only heads are skipped, as in the
        reference's eval branch). Call under ``torch.inference_mode()`` with the module in eval mode.
        """
        H, W = left.shape[2], left.shape[3]  # symbolic under torch.export
        _, _, d4, s4, st3, st2 = self._stages(left, right)
        full = (H, W)
        return StereoMaps(
            disparity=_to_full(st2.disparity, 2, full),
            uncertainty=_to_full(st2.std, 2, full),
            disparity_s3=_to_full(st3.disparity, 4, full),
            uncertainty_s3=_to_full(st3.std, 4, full),
            disparity_s4=_to_full(d4, 8, full),
            uncertainty_s4=_to_full(s4, 8, full),
        )

    def forward_train(self, left: torch.Tensor, right: torch.Tensor) -> list[torch.Tensor]:
        """Training forward: the nine B×H×W disparities (px) of ARCHITECTURE.md §9, coarse to fine.

        Order: pred0_4, pred1_4, pred2_s4, pred0_s3, predmid_s3, pred1_s3, pred0_s2, predmid_s2, pred1_s2.
        """
        return self._train(left, right)[0]

    def forward_train_with_distributions(self, left: torch.Tensor, right: torch.Tensor) -> TrainOutput:
        """:meth:`forward_train` plus the s3 and s2 distributions over their planes (training only).

        The same computation (the nine outputs are bit-identical to :meth:`forward_train`'s): the
        stage logits and planes are tensors that forward already makes, returned instead of dropped.
        """
        outs, st3, st2 = self._train(left, right)
        return TrainOutput(
            disparities=outs,
            s3=StageDistribution(logits=st3.logits, planes=st3.samples, scale=4),
            s2=StageDistribution(logits=st2.logits, planes=st2.samples, scale=2),
            uncertainty=_to_full(st2.std, 2, (left.shape[2], left.shape[3])),
        )

    def _train(self, left: torch.Tensor, right: torch.Tensor) -> tuple[list[torch.Tensor], _Cascade, _Cascade]:
        """The training forward shared by both training contracts: (nine outputs, s3, s2)."""
        H, W = left.shape[2], left.shape[3]  # symbolic under torch.export
        D = self.config.max_disparity
        cost0_4, out1_4, d4, _, st3, st2 = self._stages(left, right)

        def dense(head: nn.Module, x: torch.Tensor) -> torch.Tensor:
            # Coarse 1/8 logits resized trilinearly to the full D×H×W, then a dense soft-argmin.
            cost = F.interpolate(head(x), [D, H, W], mode="trilinear", align_corners=True).squeeze(1)
            return cv.disparity_regression(F.softmax(cost, dim=1), D)

        def sparse(head: nn.Module, x: torch.Tensor, samples: torch.Tensor, scale: int) -> torch.Tensor:
            prob = F.softmax(head(x).squeeze(1), dim=1)
            return _to_full(cv.regression_over_samples(prob, samples), scale, (H, W))

        outs = [
            dense(self.classif0, cost0_4),
            dense(self.classif1, out1_4),
            _to_full(d4, 8, (H, W)),
            sparse(self.confidence_classif0_s3, st3.cost0, st3.samples, 4),
            sparse(self.confidence_classifmid_s3, st3.out1, st3.samples, 4),
            _to_full(st3.disparity, 4, (H, W)),
            sparse(self.confidence_classif0_s2, st2.cost0, st2.samples, 2),
            sparse(self.confidence_classifmid_s2, st2.out1, st2.samples, 2),
            _to_full(st2.disparity, 2, (H, W)),
        ]
        return outs, st3, st2

    def forward(
        self, left: torch.Tensor, right: torch.Tensor
    ) -> list[torch.Tensor] | tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]:
        """The reference contract: nine outputs in train mode, ``([final], [s3], [s4])`` in eval."""
        if self.training:
            return self.forward_train(left, right)
        out = self.infer(left, right)
        return [out.disparity], [out.disparity_s3], [out.disparity_s4]
