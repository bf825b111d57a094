"""The six-map result of CFNet's inference contract, one type for tensors and arrays (torch-free).

``StereoMaps[torch.Tensor]`` is what :meth:`model.cfnet.CFNet.infer` returns (B×H×W tensors);
``StereoMaps[np.ndarray]`` is what the predictors return (:class:`model.predictor.Predictor`,
:class:`model.backends.ExportedPredictor`: (H, W) per pair, (B, H, W) for a batch). Every map is
float32 at the input resolution, in full-resolution pixels; ``uncertainty*`` is the standard
deviation of the stage's disparity distribution, scaled and resized like the stage's disparity.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Generic, TypeVar

#: ``torch.Tensor`` or ``np.ndarray``.
ArrayT = TypeVar("ArrayT")


@dataclass(frozen=True)
class StereoMaps(Generic[ArrayT]):
    """Final disparity and uncertainty, and the 1/4- (``_s3``) and 1/8-stage (``_s4``) ones, px."""

    disparity: ArrayT
    uncertainty: ArrayT
    disparity_s3: ArrayT
    uncertainty_s3: ArrayT
    disparity_s4: ArrayT
    uncertainty_s4: ArrayT

    def fields(self) -> tuple[ArrayT, ...]:
        """The six maps in field order."""
        return (
            self.disparity, self.uncertainty, self.disparity_s3, self.uncertainty_s3,
            self.disparity_s4, self.uncertainty_s4,
        )  # fmt: skip

    def __getitem__(self, i: int) -> StereoMaps[ArrayT]:
        """The i-th pair of a batch."""
        maps: tuple[Any, ...] = self.fields()
        return StereoMaps(*(m[i] for m in maps))
