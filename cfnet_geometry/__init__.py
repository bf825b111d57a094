"""The input geometry of CFNet, shared by the model and the service (torch-free, numpy-free).

The network downsamples by 2 five times on the way to its 1/32 hourglass, so it takes images
whose sides are multiples of :data:`PAD_MULTIPLE` (32): an image is zero-padded at the top and on
the right up to the next multiple (no pad when a side is aligned) and its maps are cropped back.
:data:`MIN_SIDE` (64 px) is the smallest side the service and the predictor accept.

Why a package of its own: ``model`` (the preprocessing, the exported-model backends) and
``service`` (the batcher buckets requests by padded shape; decoding refuses images below the
minimum side; ``/v1/model`` reports it) both need these numbers, and neither may import the
other (the import contracts in ``pyproject.toml``: the front-end never loads the model package,
the model knows nothing of the service). :func:`crop` works on numpy arrays and torch tensors
alike (plain slicing), so the model's torch and numpy paths crop with the same code.
"""

from __future__ import annotations

from typing import Any, NamedTuple, TypeVar, cast

__all__ = ["MIN_SIDE", "PAD_MULTIPLE", "Padding", "crop", "padded_shape", "padded_size"]

#: Pad multiple of the network (its coarsest feature map is 1/32 of the input).
PAD_MULTIPLE = 32
#: Smallest accepted image side, px.
MIN_SIDE = 64


def padded_size(n: int, multiple: int = PAD_MULTIPLE) -> int:
    """Smallest multiple of ``multiple`` that is >= ``n`` (``n`` itself when already aligned)."""
    return -(-n // multiple) * multiple


def padded_shape(height: int, width: int, multiple: int = PAD_MULTIPLE) -> tuple[int, int]:
    """``(H, W)`` of a ``height`` x ``width`` image after padding each side up to ``multiple``."""
    return padded_size(height, multiple), padded_size(width, multiple)


class Padding(NamedTuple):
    """Rows added at the top and columns added on the right, px (equal to the tuple ``(top, right)``)."""

    top: int
    right: int

    @classmethod
    def of(cls, height: int, width: int, multiple: int = PAD_MULTIPLE) -> Padding:
        """The padding that takes a ``height`` x ``width`` image to multiples of ``multiple``."""
        return cls(top=padded_size(height, multiple) - height, right=padded_size(width, multiple) - width)


#: A numpy array or a torch tensor: anything with ``.shape`` that slices like one.
ArrayT = TypeVar("ArrayT")


def crop(x: ArrayT, pad: Padding) -> ArrayT:
    """Undo a top/right pad on a ``...×H×W`` array or tensor (a view; works when either pad is 0)."""
    array: Any = x
    h, w = int(array.shape[-2]), int(array.shape[-1])
    return cast(ArrayT, array[..., pad.top : h, 0 : w - pad.right])
