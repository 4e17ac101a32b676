"""The outputs of one episode: ``steps.json`` (the numbers), ``attention.mp4``, ``frames.png``,
``modality_mass.png``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lerobot_caat.viz.plots import contact_phases, frame_strip, plot_modality_mass
from lerobot_caat.viz.rollout import EpisodeTrace
from lerobot_caat.viz.video import compose_images, episode_frames, write_mp4

RECORD_NOTE = (
    "One step is one select_action call. The policy runs its model only when its action queue is empty "
    "(every n_action_steps calls); the steps in between hold that call's record: record_step is the step "
    "whose model call produced the numbers of a step. caat_diffusion and caat_pi0 record their readout at "
    "the last denoising step (the one that produces the action chunk)."
)


def _round(x, digits: int = 5):
    if isinstance(x, np.ndarray):
        return np.round(x.astype(np.float64), digits).tolist()
    if isinstance(x, float):
        return round(x, digits)
    return x


def episode_numbers(
    trace: EpisodeTrace, policy, checkpoint: str, task: str | None, layer, grip_index: int | None
) -> dict:
    """The per-step numbers behind every picture (written as ``steps.json``)."""
    steps = []
    for t, (s, rs) in enumerate(zip(trace.steps, trace.record_step, strict=True)):
        total = sum(s.mass_raw.values())
        steps.append(
            {
                "step": t,
                "record_step": rs,
                "mass": {k: _round(v) for k, v in s.mass.items()},
                "mass_raw": {k: _round(v) for k, v in s.mass_raw.items()},
                "image_mass": {
                    k: _round(float(m.sum() / total) if total > 0 else 0.0) for k, m in s.maps.items()
                },
                "contact_prob": [_round(p) for p in s.contact_prob],
                "z": s.z,
                "gamma_v": _round(s.gamma_v),
                "gamma_tau": _round(s.gamma_tau),
                "keep_ratio": {k: _round(float(v.mean())) for k, v in s.keep.items()},
                "grip_command": None if grip_index is None else _round(float(trace.actions[t][grip_index])),
                "contact_gt": None if trace.contact_gt is None else _round(np.asarray(trace.contact_gt[t])),
                "maps": {k: _round(v) for k, v in s.maps.items()},
                "keep": {k: v.astype(int).tolist() for k, v in s.keep.items()},
            }
        )
    first = trace.steps[0]
    return {
        "checkpoint": checkpoint,
        "policy_type": policy.name,
        "fusion": policy.config.fusion,
        "scaling": getattr(policy.config, "scaling", None),
        "task": task,
        "layer": layer,
        "source": trace.source,
        "success": trace.success,
        "n_steps": len(trace),
        "record_note": RECORD_NOTE,
        "tactile_keys": list(policy.config.tactile_sensor_keys),
        "camera_keys": list(policy.config.image_features),
        "images": {
            k: {"grid": list(np.asarray(m).shape), "region": list(first.regions.get(k, (0.0, 0.0, 1.0, 1.0)))}
            for k, m in first.maps.items()
        },
        "steps": steps,
    }


def choose_steps(numbers: dict, requested: list[int] | None = None) -> dict[int, str]:
    """Steps of the PNG strip with their labels: before, just before, at and during the first contact
    (or ``requested``).

    Chosen among the steps where the model ran (``record_step == step``), so every picture's attention was
    computed from the observation shown above it.
    """
    n = len(numbers["steps"])
    if requested:
        bad = [s for s in requested if not 0 <= s < n]
        if bad:
            raise ValueError(f"--strip_steps {bad} are outside the episode (steps 0..{n - 1}).")
        return {s: f"step {s}" for s in requested}
    ran = [s["step"] for s in numbers["steps"] if s["record_step"] == s["step"]]
    phases, _ = contact_phases(numbers)
    if not phases.any():
        picks = sorted({ran[round(i * (len(ran) - 1) / 3)] for i in range(4)})
        return {s: f"step {s} (no contact)" for s in picks}
    start = int(np.argmax(phases))
    before = [s for s in ran if s < start]
    during = [s for s in ran if s >= start and phases[s]]
    picks: dict[int, str] = {}
    if before:
        picks[before[len(before) // 2]] = "before contact"
        picks[before[-1]] = "just before contact"
    if during:
        picks[during[0]] = "at contact" if during[0] == start else f"at contact (from step {start}),"
        if len(during) > 1:
            picks[during[min(len(during) - 1, max(1, len(during) // 2))]] = "during contact"
    return {
        s: f"{text} step {s}" if text.endswith(",") else f"{text} (step {s})"
        for s, text in sorted(picks.items())
    }


def write_episode(
    out_dir: Path,
    trace: EpisodeTrace,
    numbers: dict,
    fps: int,
    size: int = 256,
    heatmap_norm: str = "panel",
    interpolation: str = "bilinear",
    strip_steps: list[int] | None = None,
    progress=None,
) -> dict[str, Path]:
    """Write the four outputs of one episode into ``out_dir``; returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": out_dir / "steps.json",
        "video": out_dir / "attention.mp4",
        "strip": out_dir / "frames.png",
        "mass": out_dir / "modality_mass.png",
    }
    paths["json"].write_text(json.dumps(numbers, indent=1))
    frames = episode_frames(numbers, trace.images, size, heatmap_norm, interpolation, progress=progress)
    write_mp4(paths["video"], frames, fps)
    chosen = choose_steps(numbers, strip_steps)
    raw = {
        s: compose_images(
            numbers, trace.images, s, size, heatmap_norm, interpolation, overlay=False, compact=True
        )
        for s in chosen
    }
    over = {
        s: compose_images(numbers, trace.images, s, size, heatmap_norm, interpolation, compact=True)
        for s in chosen
    }
    frame_strip(numbers, raw, over, chosen, paths["strip"])
    fig = plot_modality_mass(numbers)
    fig.savefig(paths["mass"])
    import matplotlib.pyplot as plt

    plt.close(fig)
    return paths
