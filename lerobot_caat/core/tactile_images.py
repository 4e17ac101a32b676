"""The single transform applied to every tactile frame, current or reference.

Keeping it in one function is what makes "T_ref is processed exactly like T_t" true by construction: the
processor step, the first-frame reference cache and the blank-image reference all call it.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor


def check_tactile_frame(
    key: str, frame: Tensor, channels: int | None = None, check_finite: bool = True
) -> None:
    """Raise a clear error for a tactile frame that cannot be used (wrong rank/channels, NaN/inf).

    ``check_finite`` reads every value (a device sync on GPU): the processor step does it once per batch;
    the policy then only re-checks shapes.
    """
    if not isinstance(frame, Tensor):
        raise TypeError(f"tactile key {key!r} must be a torch.Tensor, got {type(frame).__name__}.")
    if frame.ndim < 3:
        raise ValueError(f"tactile key {key!r} must be (..., C, H, W), got shape {tuple(frame.shape)}.")
    if channels is not None and frame.shape[-3] != channels:
        raise ValueError(
            f"tactile key {key!r} has {frame.shape[-3]} channels, expected {channels} "
            f"(shape {tuple(frame.shape)}, expected (..., {channels}, H, W))."
        )
    if check_finite and frame.is_floating_point() and not torch.isfinite(frame).all():
        bad = (~torch.isfinite(frame)).sum().item()
        raise ValueError(f"tactile key {key!r} contains {bad} NaN/inf values.")


def prepare_tactile(frame: Tensor, image_size: tuple[int, int], normalization: str) -> Tensor:
    """Resize a (..., C, H, W) tactile frame in [0, 1] to ``image_size`` and normalise it.

    uint8 frames are scaled to [0, 1] first. "symmetric" maps [0, 1] to [-1, 1]: a fixed affine map, so an
    untouched sensor (per-pixel std 0 over the dataset) never causes a division by zero, and ImageNet
    statistics (meaningless for gel images) are never applied.
    """
    if frame.dtype == torch.uint8:
        frame = frame.float() / 255.0
    elif not frame.is_floating_point():
        frame = frame.float()
    lead = frame.shape[:-3]
    c, h, w = frame.shape[-3:]
    if (h, w) != tuple(image_size):
        flat = frame.reshape(-1, c, h, w)
        flat = F.interpolate(
            flat, size=tuple(image_size), mode="bilinear", align_corners=False, antialias=True
        )
        frame = flat.reshape(*lead, c, *image_size)
    if normalization == "symmetric":
        frame = frame * 2.0 - 1.0
    return frame


def tactile_transform(config) -> Callable[[Tensor], Tensor]:
    """:func:`prepare_tactile` bound to a CAAT config's size and normalisation."""
    return partial(
        prepare_tactile,
        image_size=tuple(config.tactile_image_size),
        normalization=config.tactile_normalization,
    )
