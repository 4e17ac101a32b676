"""Token maps -> pictures: upsample a token grid onto its image, colour it, blend it, hatch masked tokens.

All functions take and return uint8 HWC RGB arrays (or float maps) and use OpenCV, which LeRobot already
depends on.
"""

from __future__ import annotations

import cv2
import numpy as np

# Heat colour map (OpenCV's inferno: black -> purple -> orange -> yellow, readable on grey scenes).
COLORMAP = cv2.COLORMAP_INFERNO
INTERPOLATIONS = {"bilinear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}


def _cell_box(region: tuple[float, float, float, float], shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """The pixel box (top, left, bottom, right) of ``region`` (image fractions) in an image of ``shape``."""
    h, w = shape
    top, left, bottom, right = region
    return round(top * h), round(left * w), round(bottom * h), round(right * w)


def upsample(
    grid: np.ndarray,
    shape: tuple[int, int],
    region: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0),
    interpolation: str = "bilinear",
) -> np.ndarray:
    """(rows, cols) token map -> (H, W) float map on an image of ``shape``; 0 outside ``region``.

    Cell (i, j) covers rows ``[top + i * cell_h, top + (i + 1) * cell_h)`` of the region (and likewise
    columns), so the bilinear map peaks at the centre of the token with the largest weight.
    """
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {list(INTERPOLATIONS)}, got {interpolation!r}.")
    h, w = shape
    top, left, bottom, right = _cell_box(region, shape)
    box_h, box_w = max(1, bottom - top), max(1, right - left)
    big = cv2.resize(grid.astype(np.float32), (box_w, box_h), interpolation=INTERPOLATIONS[interpolation])
    out = np.zeros((h, w), dtype=np.float32)
    # The region may extend past the image (padding) or cover part of it (crop): paste the overlap.
    y0, x0, y1, x1 = max(top, 0), max(left, 0), min(bottom, h), min(right, w)
    if y1 > y0 and x1 > x0:
        out[y0:y1, x0:x1] = big[y0 - top : y1 - top, x0 - left : x1 - left]
    return out


def value_range(grid: np.ndarray) -> tuple[float, float]:
    """(low, high) of a token map's colour scale: its smallest and largest weight over the tokens that are
    keys (non-zero), so that the pattern of a near-uniform map is visible; (0, max) when that is degenerate."""
    present = grid[grid > 0]
    if present.size == 0:
        return 0.0, 0.0
    low, high = float(present.min()), float(present.max())
    return (low, high) if high > low else (0.0, high)


def normalise(grid: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    """Token weights -> [0, 1] on the colour scale ``(low, high)``; tokens that are not keys stay 0."""
    low, high = scale
    if high <= low:
        return np.zeros_like(grid, dtype=np.float32)
    return np.where(grid > 0, np.clip((grid - low) / (high - low), 0.0, 1.0), 0.0).astype(np.float32)


def colourise(strength: np.ndarray) -> np.ndarray:
    """(H, W) map in [0, 1] -> uint8 RGB heat colours."""
    bgr = cv2.applyColorMap((np.clip(strength, 0.0, 1.0) * 255).astype(np.uint8), COLORMAP)
    return bgr[..., ::-1].copy()


def blend(image: np.ndarray, strength: np.ndarray, alpha: float = 0.7) -> np.ndarray:
    """The image with heat colours on top; the opacity follows the heat, so cold regions stay visible."""
    opacity = alpha * (0.1 + 0.9 * np.clip(strength, 0.0, 1.0))[..., None]
    mixed = image.astype(np.float32) * (1 - opacity) + colourise(strength).astype(np.float32) * opacity
    return np.clip(mixed, 0, 255).astype(np.uint8)


def hatch_masked(image: np.ndarray, keep: np.ndarray, spacing: int = 8) -> np.ndarray:
    """Grey diagonal hatching over the cells of tokens removed by Dynamic Tactile Masking (``keep`` False)."""
    h, w = image.shape[:2]
    rows, cols = keep.shape
    masked = cv2.resize((~keep).astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    yy, xx = np.mgrid[:h, :w]
    lines = ((xx + yy) % spacing) < max(1, spacing // 3)
    out = image.copy()
    dim = masked & ~lines
    out[dim] = (out[dim].astype(np.float32) * 0.55).astype(np.uint8)
    out[masked & lines] = (170, 170, 170)
    return out


def draw_region(image: np.ndarray, region: tuple[float, float, float, float]) -> np.ndarray:
    """A thin grey frame around the part of the image the token grid covers (when not the whole image)."""
    if tuple(region) == (0.0, 0.0, 1.0, 1.0):
        return image
    top, left, bottom, right = _cell_box(region, image.shape[:2])
    out = image.copy()
    cv2.rectangle(out, (left, top), (right - 1, bottom - 1), (150, 150, 150), 1)
    return out


def resize(image: np.ndarray, size: int) -> np.ndarray:
    """Resize to ``size`` pixels high (width by aspect), smoothly for upscaling small observations."""
    h, w = image.shape[:2]
    width = max(1, round(w * size / h))
    return cv2.resize(image, (width, size), interpolation=cv2.INTER_CUBIC if size > h else cv2.INTER_AREA)


def label(image: np.ndarray, text: str, line: int = 0, colour=(255, 255, 255)) -> np.ndarray:
    """Text with a dark outline in the top-left corner (``line`` 0, 1, ... from the top)."""
    out = image.copy()
    scale = max(0.4, image.shape[0] / 520)
    y = int(18 * scale / 0.5) * (line + 1)
    for thickness, c in ((3, (0, 0, 0)), (1, colour)):
        cv2.putText(out, text, (5, y), cv2.FONT_HERSHEY_SIMPLEX, scale, c, thickness, cv2.LINE_AA)
    return out


def attention_panel(
    image: np.ndarray,
    grid: np.ndarray | None,
    size: int,
    region: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0),
    keep: np.ndarray | None = None,
    scale: tuple[float, float] | None = None,
    interpolation: str = "bilinear",
) -> np.ndarray:
    """One image at ``size`` pixels high with its token map blended on (None: the image alone) and its
    masked tokens hatched. ``scale``: the colour scale's (low, high) weights (None: :func:`value_range`)."""
    shown = resize(image, size)
    if grid is not None:
        strength = normalise(grid, value_range(grid) if scale is None else scale)
        shown = blend(shown, upsample(strength, shown.shape[:2], region, interpolation))
        shown = draw_region(shown, region)
    if keep is not None:
        shown = hatch_masked(shown, keep)
    return shown
