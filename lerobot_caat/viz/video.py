"""Video frames of an episode: every image with its readout attention, a header, the timeline strip.

One frame per step: the camera(s) and each tactile image side by side, each overlaid with the attention its
tokens receive (masked tactile tokens hatched), over the episode's contact / gamma / grip strip with a cursor
at the current step. Written as H.264 MP4 with LeRobot's ``write_video`` (PyAV), as ``lerobot-eval``'s
episode videos are.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from lerobot.utils.io_utils import write_video

from lerobot_caat.viz.overlay import attention_panel, label, value_range
from lerobot_caat.viz.plots import timeline

HEATMAP_NORMS = ("panel", "frame")
HEADER_H = 30
GAP = 4  # white pixels between panels


def short_name(key: str) -> str:
    return key.rsplit(".", 1)[-1]


def image_share(numbers_step: dict, key: str) -> float | None:
    share = numbers_step.get("image_mass", {}).get(key)
    return None if share is None else float(share)


def compose_images(
    numbers: dict,
    images: dict[str, list[np.ndarray]],
    step: int,
    size: int,
    heatmap_norm: str = "panel",
    interpolation: str = "bilinear",
    overlay: bool = True,
    compact: bool = False,
) -> np.ndarray:
    """The images of one step side by side (``overlay=False``: the raw observations), ``size`` pixels high.

    ``compact``: the tactile images stacked in one column beside the camera(s) (the PNG strip's layout).
    """
    if heatmap_norm not in HEATMAP_NORMS:
        raise ValueError(f"--heatmap_norm must be one of {list(HEATMAP_NORMS)}, got {heatmap_norm!r}.")
    s = numbers["steps"][step]
    maps = {k: np.asarray(v) for k, v in s["maps"].items()}
    scale = (
        (0.0, max((float(m.max()) for m in maps.values()), default=0.0)) if heatmap_norm == "frame" else None
    )
    tactile = set(numbers["tactile_keys"]) if compact else set()
    n_tactile = sum(k in tactile for k in images)
    tactile_size = (size - GAP * (n_tactile - 1)) // max(1, n_tactile)
    panels, column = [], []
    for key in images:
        grid = maps.get(key) if overlay else None
        keep = s["keep"].get(key) if overlay else None
        region = tuple(numbers["images"].get(key, {}).get("region", (0.0, 0.0, 1.0, 1.0)))
        keep = None if keep is None else np.asarray(keep, dtype=bool)
        height = tactile_size if key in tactile else size
        panel = attention_panel(images[key][step], grid, height, region, keep, scale, interpolation)
        panel = label(panel, short_name(key))
        share = image_share(s, key)
        if overlay and share is not None:
            panel = label(panel, f"{100 * share:.0f}% of attention", line=1, colour=(255, 230, 120))
            if grid is not None and grid.max() > 0:  # the ends of the colour scale, per token
                low, high = value_range(grid) if scale is None else scale
                panel = label(
                    panel, f"{100 * low:.1f}-{100 * high:.1f}% /token", line=2, colour=(255, 230, 120)
                )
        if overlay and keep is not None:
            panel = label(panel, f"kept {int(keep.sum())}/{keep.size}", line=3, colour=(200, 200, 200))
        if key in tactile:
            column += [panel, np.full((GAP, panel.shape[1], 3), 255, dtype=np.uint8)]
        else:
            panels += [panel, np.full((size, GAP, 3), 255, dtype=np.uint8)]  # white gap
    if column:
        stacked = np.concatenate(column[:-1], axis=0)
        panels.append(np.pad(stacked, ((0, size - stacked.shape[0]), (0, 0), (0, 0)), constant_values=255))
    else:
        panels = panels[:-1]
    return np.concatenate(panels, axis=1)


def header(numbers: dict, step: int, width: int) -> np.ndarray:
    s = numbers["steps"][step]
    bar = np.full((HEADER_H, width, 3), 30, dtype=np.uint8)
    parts = [f"step {step}/{len(numbers['steps']) - 1}", f"z={int(s['z'])}"]
    parts.append("p=" + ",".join(f"{p:.2f}" for p in s["contact_prob"]))
    if s["gamma_v"] is not None:
        parts.append(f"gamma_v={s['gamma_v']:.2f} gamma_tau={s['gamma_tau']:.2f}")
    if s["record_step"] != step:
        parts.append(f"(record of step {s['record_step']})")
    colour = (90, 230, 110) if s["z"] else (230, 230, 230)
    cv2.putText(bar, "  ".join(parts), (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    return bar


def episode_frames(
    numbers: dict,
    images: dict[str, list[np.ndarray]],
    size: int = 256,
    heatmap_norm: str = "panel",
    interpolation: str = "bilinear",
    strip_height: int = 150,
    progress=None,
) -> list[np.ndarray]:
    """One RGB frame per step (even width and height, for yuv420p)."""
    n = len(numbers["steps"])
    first = compose_images(numbers, images, 0, size, heatmap_norm, interpolation)
    width = first.shape[1] + first.shape[1] % 2
    strip, (x0, x1) = timeline(numbers, width, strip_height)
    frames = []
    for step in range(n) if progress is None else progress(range(n)):
        body = (
            first if step == 0 else compose_images(numbers, images, step, size, heatmap_norm, interpolation)
        )
        body = np.pad(body, ((0, 0), (0, width - body.shape[1]), (0, 0)), constant_values=255)
        cursor = strip.copy()
        x = int(round(x0 + (x1 - x0) * step / max(1, n - 1)))
        cv2.line(cursor, (x, 0), (x, cursor.shape[0] - 1), (220, 0, 0), 2)
        frame = np.concatenate([header(numbers, step, width), body, cursor], axis=0)
        if frame.shape[0] % 2:
            frame = np.pad(frame, ((0, 1), (0, 0), (0, 0)))
        frames.append(frame)
    return frames


def write_mp4(path: Path, frames: list[np.ndarray], fps: int) -> None:
    """H.264 MP4 with LeRobot's ``write_video`` (PyAV)."""
    write_video(str(path), frames, fps)
