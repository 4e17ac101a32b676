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


def prepare_tactile(
    frame: Tensor,
    image_size: tuple[int, int],
    normalization: str,
    value_range: tuple[float, float] | None = None,
) -> Tensor:
    """Resize a (..., C, H, W) tactile frame to ``image_size`` and normalise it.

    Images (``value_range`` None): values in [0, 1]; uint8 frames are scaled to [0, 1] first. Taxel arrays
    (``value_range`` = (lo, hi)): raw float values, mapped lo -> 0, hi -> 1 (not clipped), with no /255.
    Then "symmetric" maps [0, 1] to [-1, 1]. Both are fixed affine maps, so an untouched sensor (per-pixel
    std 0 over the dataset) never causes a division by zero, and ImageNet statistics (meaningless for gel
    images or taxels) are never applied. Resizing is bilinear with antialiasing, a linear map too, so a
    4x4 taxel grid becomes an image-sized frame for the encoder and detector.
    """
    if value_range is not None:
        lo, hi = value_range
        frame = (frame.float() - lo) / (hi - lo)
    elif frame.dtype == torch.uint8:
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


def tactile_value_range(config) -> tuple[float, float] | None:
    """The (lo, hi) range map of a CAAT config's taxel sensors; None for image sensors."""
    if not config.tactile_taxels:
        return None
    return tuple(float(v) for v in config.tactile_value_range)


def tactile_transform(config) -> Callable[[Tensor], Tensor]:
    """:func:`prepare_tactile` bound to a CAAT config's size, normalisation and taxel value range."""
    return partial(
        prepare_tactile,
        image_size=tuple(config.tactile_image_size),
        normalization=config.tactile_normalization,
        value_range=tactile_value_range(config),
    )


def batch_taxel_frame(frame: Tensor, two_d: bool) -> Tensor:
    """A raw taxel frame as (B, ..., C, H, W).

    An unbatched frame ((C, H, W), or (H, W) for a sensor recorded as (H, W): ``two_d``) gets a batch dim of
    1, as LeRobot's ``to_batch_processor`` gives ``observation.images.*`` only; a ``two_d`` one a channel dim.
    """
    if frame.ndim == (2 if two_d else 3):
        frame = frame.unsqueeze(0)
    return frame.unsqueeze(-3) if two_d else frame
