"""Does the policy use touch? Per-frame action changes under touch ablations, summarised and judged.

:func:`run_touch_use` feeds every chosen dataset frame through the checkpoint's preprocessor and predicts the
action chunk three times: with the recorded touch, with touch frozen at its reference and with touch shuffled
across episodes (:mod:`.touch_ablation`). The sampling noise of diffusion and flow-matching heads is the same
in the three calls (the global RNG is reseeded), so a change comes from touch alone and is exactly zero for a
policy whose actions do not depend on it.

Changes are measured in units of the recorded action's spread: per action dimension d, |a_ablated - a| / std_d
(LeRobot's dataset statistics), averaged over the predicted chunk. Frames are split at each episode's first
contact (``before_contact``: steps before it; ``after_contact``: from it on), taken from the dataset's contact
labels, or, without labels, from lerobot-caat-label-contact's rule on |T_t - T_ref|.

The verdict (:func:`touch_use_verdict`): the policy **uses touch** when some action dimension moves, on
average over the after-contact frames (all frames when no episode reaches contact), by at least
``threshold`` standard deviations of that dimension under one of the ablations; else it **ignores touch**.
The largest dimension counts, not the mean over dimensions, because touch typically drives a few commands
(the grip, the approach height) and averaging over the others would dilute exactly those; the after-contact
frames count because before contact the reference and the real touch agree (freezing changes nothing there).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Sequence

import numpy as np
import torch

from lerobot_caat.diagnosis.episodes import stack_items
from lerobot_caat.diagnosis.readout import modality_masses, tactile_state
from lerobot_caat.diagnosis.touch_ablation import TOUCH_ABLATIONS, ablate_touch

VERDICTS = ("uses touch", "ignores touch")
PHASES = ("before_contact", "after_contact", "all")
# Action dimensions whose recorded std is at most this are constant in the dataset: left out of the changes.
CONSTANT_ACTION_STD = 1e-8


def derived_contact(policy, batch: dict) -> np.ndarray:
    """(B,) contact by lerobot-caat-label-contact's rule (its default threshold for the sensors' form) on the
    policy's own processed frames and references: any sensor whose score exceeds the threshold."""
    from lerobot_caat.datasets.contact_labels import ContactScoreConfig, default_threshold, score_for

    config = policy.config
    inputs = policy.gather_tactile(batch)
    tactile, reference = inputs.tactile, inputs.reference
    if tactile.ndim == 6:  # observation history: the current step
        tactile, reference = tactile[:, -1], reference[:, -1]
    diff = (tactile - reference).abs().float()
    if config.tactile_normalization == "symmetric":  # the rule measures in [0, 1] units, before that map
        diff = diff / 2
    per_pixel = diff.mean(dim=-3)
    form = config.tactile_form
    score_cfg = ContactScoreConfig()
    score = score_for(score_cfg, form)
    if score == "mean_abs":
        scores = per_pixel.mean(dim=(-2, -1))
    else:
        scores = (per_pixel > score_cfg.pixel_epsilon).float().mean(dim=(-2, -1))
    return (scores > default_threshold(form, score)).any(dim=1).cpu().numpy()


def _predict(policy, postprocessor, batch: dict, noise_seed: int) -> torch.Tensor:
    """(B, n, A) predicted action chunk in dataset units (the checkpoint's postprocessor), the sampling noise
    of diffusion / flow-matching heads drawn from ``noise_seed``."""
    torch.manual_seed(noise_seed)
    chunk = policy.predict_action_chunk(batch)
    b, n, a = chunk.shape
    return postprocessor(chunk.reshape(b * n, a)).reshape(b, n, -1).float().cpu()


@torch.no_grad()
def run_touch_use(
    policy,
    preprocessor,
    postprocessor,
    dataset,
    frames: Sequence[tuple[int, int, int]],
    donors: Sequence[int],
    action_std: torch.Tensor,
    label_key: str | None,
    batch_size: int = 32,
    seed: int = 0,
    progress: Callable | None = None,
) -> dict[str, np.ndarray | None]:
    """Per-frame arrays of the diagnosis.

    Args:
        frames: (episode, step, dataset index) of each frame (:func:`.episodes.episode_frames`).
        donors: dataset index of each frame's shuffled touch (:func:`.episodes.donor_indices`).
        action_std: (A,) recorded action std (dims at most :data:`CONSTANT_ACTION_STD` are left out: NaN).
        label_key: the dataset's contact label key, or None (contact then derived from touch).
        progress: wraps the batch iterator (a tqdm bar).

    Returns ``episode``, ``step`` (F,); ``contact`` (F,) bool and ``contact_derived`` (F,) bool;
    ``change_<ablation>`` (F, A) mean |delta action| / std over the chunk; ``error`` (F, A) |first predicted
    action - recorded action| / std; ``z``, ``keep_ratio`` (F,); ``mass_<group>`` (F,) or None.
    """
    std = action_std.float().clone()
    std[std <= CONSTANT_ACTION_STD] = float("nan")
    out: dict[str, list] = defaultdict(list)
    starts = range(0, len(frames), batch_size)
    for n_batch, i in enumerate(progress(starts) if progress else starts):
        rows = frames[i : i + batch_size]
        raw = stack_items([dataset[idx] for _, _, idx in rows])
        donor_raw = stack_items([dataset[idx] for idx in donors[i : i + batch_size]])
        recorded = raw.pop("action").float()
        donor_raw.pop("action")
        if label_key is not None:
            label = raw[label_key].float()
            out["contact"].append((label.reshape(len(rows), -1) > 0.5).any(1).numpy())
        batch, donor = preprocessor(raw), preprocessor(donor_raw)

        noise_seed = seed + n_batch  # the same sampling noise for the real and the ablated touch
        with policy.capture_attention() as record:
            actions = _predict(policy, postprocessor, batch, noise_seed)
        masses = modality_masses(policy, record)
        for name, value in (masses or {}).items():
            out[f"mass_{name}"].append(value.numpy())
        state = tactile_state(policy, record, len(rows))
        out["z"].append(state["contact"].numpy())
        out["keep_ratio"].append(state["keep_ratio"].numpy())
        out["contact_derived"].append(derived_contact(policy, batch))
        for mode in TOUCH_ABLATIONS:
            ablated = ablate_touch(policy, batch, mode, donor if mode == "shuffled" else None)
            # Recorded too: recording the weights takes another attention kernel, whose rounding differs.
            with policy.capture_attention():
                ablated = _predict(policy, postprocessor, ablated, noise_seed)
            out[f"change_{mode}"].append(((ablated - actions).abs() / std).mean(1).numpy())
        out["error"].append(((actions[:, 0] - recorded.reshape(len(rows), -1)).abs() / std).numpy())
        out["episode"].append(np.array([e for e, _, _ in rows]))
        out["step"].append(np.array([t for _, t, _ in rows]))
    arrays = {k: np.concatenate(v) for k, v in out.items()}
    if label_key is None:
        arrays["contact"] = arrays["contact_derived"]
    return arrays


def after_first_contact(episode: np.ndarray, step: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """(F,) True from each episode's first contact frame on (none for an episode that never touches)."""
    after = np.zeros(len(episode), dtype=bool)
    for e in np.unique(episode):
        rows = episode == e
        touched = step[rows][contact[rows]]
        if touched.size:
            after[rows] = step[rows] >= touched.min()
    return after


def _phase_masks(arrays: dict) -> dict[str, np.ndarray]:
    after = after_first_contact(arrays["episode"], arrays["step"], arrays["contact"].astype(bool))
    return {"before_contact": ~after, "after_contact": after, "all": np.ones_like(after)}


def _mean(values: np.ndarray, mask: np.ndarray) -> float | None:
    return float(values[mask].mean()) if mask.any() else None


def _per_dim(values: np.ndarray, mask: np.ndarray, names: list[str]) -> dict | None:
    if not mask.any():
        return None
    per_dim = values[mask].mean(axis=0)  # constant dims are NaN on every frame and stay NaN
    dims = {n: (None if np.isnan(v) else float(v)) for n, v in zip(names, per_dim, strict=True)}
    finite = [v for v in dims.values() if v is not None]
    return {
        "frames": int(mask.sum()),
        "mean": float(np.mean(finite)) if finite else None,
        "max_dim": max(finite) if finite else None,
        "per_dim": dims,
    }


def summarise_touch_use(arrays: dict, action_names: list[str], labelled: bool) -> dict:
    """The report's numbers (JSON-ready): per phase action changes, error, detector, keep ratio, masses.
    ``labelled``: ``arrays["contact"]`` holds the dataset's labels (the detector is then scored on them)."""
    phases = _phase_masks(arrays)
    contact, z, step = arrays["contact"].astype(bool), arrays["z"].astype(bool), arrays["step"]
    summary: dict = {
        "frames": {p: int(m.sum()) for p, m in phases.items()},
        "action_change": {
            mode: {p: _per_dim(arrays[f"change_{mode}"], m, action_names) for p, m in phases.items()}
            for mode in TOUCH_ABLATIONS
        },
        "action_error": {p: _per_dim(arrays["error"], m, action_names) for p, m in phases.items()},
        "dtm_keep_ratio": {p: _mean(arrays["keep_ratio"], m) for p, m in phases.items()},
    }
    first = step == 0
    detector = {
        "contact_rate": float(z.mean()),
        "contact_rate_first_frames": float(z[first].mean()) if first.any() else None,
    }
    if labelled:
        detector |= {
            "accuracy": float((z == contact).mean()),
            "recall_in_contact": _mean(z.astype(float), contact),
            "false_alarm_off_contact": _mean(z.astype(float), ~contact),
        }
    summary["detector"] = detector
    groups = [k.removeprefix("mass_") for k in arrays if k.startswith("mass_")]
    summary["attention_mass"] = (
        {p: {g: _mean(arrays[f"mass_{g}"], m) for g in groups} for p, m in phases.items()}
        if groups
        else "n/a"
    )
    return summary


def touch_use_verdict(summary: dict, threshold: float) -> dict:
    """ "uses touch" / "ignores touch" by the rule of the module docstring, with the numbers behind it."""
    phase = "after_contact" if summary["frames"]["after_contact"] > 0 else "all"
    changes = {}
    for mode in TOUCH_ABLATIONS:
        entry = summary["action_change"][mode][phase]
        dims = {k: v for k, v in entry["per_dim"].items() if v is not None}
        top = max(dims, key=dims.get) if dims else None
        changes[mode] = (top, dims.get(top, 0.0) if top else 0.0)
    mode = max(changes, key=lambda m: changes[m][1])
    dim, statistic = changes[mode]
    verdict = VERDICTS[0] if statistic >= threshold else VERDICTS[1]
    error = summary["action_error"][phase]["per_dim"].get(dim) if dim else None
    where = "after first contact" if phase == "after_contact" else "on all frames (no contact found)"
    line = (
        f"{verdict}: {where}, frozen touch moves action '{changes['frozen'][0]}' by {changes['frozen'][1]:.4f} std "
        f"and shuffled touch moves '{changes['shuffled'][0]}' by {changes['shuffled'][1]:.4f} std (mean over "
        f"{summary['frames'][phase]} frames; threshold {threshold:g} std"
        + (f"; the policy's own error on '{dim}' there: {error:.4f} std)" if error is not None else ")")
    )
    return {
        "verdict": verdict,
        "line": line,
        "statistic": statistic,
        "ablation": mode,
        "action_dim": dim,
        "phase": phase,
        "threshold": threshold,
        "rule": (
            "uses touch when max over ablations (frozen, shuffled) and action dims of the mean |delta a_d| / "
            "std_d over after-contact frames (all frames without contact) >= threshold"
        ),
    }


def per_frame_series(arrays: dict) -> dict[str, list]:
    """The per-frame numbers, JSON-ready: ``episode``, ``step``, ``contact``, ``z``, ``keep_ratio`` and per
    ablation the largest |delta action| / std over the action dimensions (``change_<ablation>``)."""
    series = {k: arrays[k].tolist() for k in ("episode", "step", "contact", "z", "keep_ratio")}
    for mode in TOUCH_ABLATIONS:
        change = arrays[f"change_{mode}"]
        series[f"change_{mode}"] = np.where(np.isnan(change), -np.inf, change).max(1).tolist()
    return series
