"""Which frames a diagnosis reads: held-out episodes, their frames, donor frames, batches of dataset items."""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import torch

# Written by lerobot-train into every checkpoint's `pretrained_model` folder.
TRAIN_CONFIG_FILE = "train_config.json"


def episode_range(text: str) -> list[int]:
    """``"100-149"`` -> [100, ..., 149] (both ends included)."""
    try:
        lo, hi = (int(x) for x in text.split("-"))
    except ValueError:
        raise ValueError(
            f"episode range {text!r} is invalid: expected 'first-last', e.g. '100-149'."
        ) from None
    if hi < lo:
        raise ValueError(f"episode range {text!r} is empty: the last episode comes before the first.")
    return list(range(lo, hi + 1))


def training_episodes(checkpoint: str | Path) -> tuple[str | None, list[int] | None] | None:
    """(dataset repo id, ``--dataset.episodes``) of the run that saved ``checkpoint`` (None: every episode),
    or None when the folder has no ``train_config.json`` (a checkpoint not saved by lerobot-train)."""
    path = Path(checkpoint) / TRAIN_CONFIG_FILE
    if not path.is_file():
        return None
    dataset = json.loads(path.read_text()).get("dataset") or {}
    episodes = dataset.get("episodes")
    return dataset.get("repo_id"), None if episodes is None else [int(e) for e in episodes]


def held_out_episodes(
    total_episodes: int, repo_id: str, trained: tuple[str | None, list[int] | None] | None
) -> list[int]:
    """The dataset's episodes the checkpoint was not trained on.

    ``trained``: :func:`training_episodes` of the checkpoint. A checkpoint trained on another dataset holds
    out every episode of this one. Raises when it is unknown or nothing is held out: then the caller names
    the episodes (``--episodes``).
    """
    if trained is None:
        raise ValueError(
            "the checkpoint has no train_config.json, so its training episodes are unknown: name the held-out "
            "episodes with --episodes=[...]."
        )
    trained_repo, trained_episodes = trained
    if trained_repo != repo_id:
        return list(range(total_episodes))
    if trained_episodes is None:
        raise ValueError(
            f"the checkpoint was trained on every episode of {repo_id} (no --dataset.episodes), so none is held "
            "out: diagnose it on another recording, or name episodes with --episodes=[...] (they are then "
            "marked `held_out: false` in the report)."
        )
    held = sorted(set(range(total_episodes)) - set(trained_episodes))
    if not held:
        raise ValueError(
            f"the checkpoint was trained on all {total_episodes} episodes of {repo_id}: none is held out; name "
            "episodes with --episodes=[...]."
        )
    return held


def episode_bounds(meta, episodes: Sequence[int]) -> dict[int, tuple[int, int]]:
    """episode -> (first dataset index, end index) from the dataset's metadata."""
    table = meta.episodes
    total = meta.total_episodes
    bad = [e for e in episodes if not 0 <= e < total]
    if bad:
        raise ValueError(
            f"--episodes {bad} are out of range: the dataset has {total} episodes (0-{total - 1})."
        )
    return {e: (int(table["dataset_from_index"][e]), int(table["dataset_to_index"][e])) for e in episodes}


def episode_frames(bounds: dict[int, tuple[int, int]], stride: int = 1) -> list[tuple[int, int, int]]:
    """(episode, step in episode, dataset index) of every ``stride``-th frame of each episode."""
    if stride < 1:
        raise ValueError(f"stride={stride} is invalid: expected >= 1.")
    return [(e, i - start, i) for e, (start, stop) in bounds.items() for i in range(start, stop, stride)]


def donor_indices(bounds: dict[int, tuple[int, int]], frames: Sequence[tuple[int, int, int]]) -> list[int]:
    """For every frame, the dataset index whose touch the shuffled ablation shows: the same step of the next
    episode in the list (cyclically; its last frame when it is shorter), as the closed-loop ablation replays
    another episode's touch step by step."""
    episodes = list(bounds)
    if len(episodes) < 2:
        raise ValueError(
            f"the shuffled-touch ablation needs at least 2 episodes to take touch from another one; got {episodes}."
        )
    donor_of = {e: episodes[(i + 1) % len(episodes)] for i, e in enumerate(episodes)}
    out = []
    for e, t, _ in frames:
        start, stop = bounds[donor_of[e]]
        out.append(start + min(t, stop - start - 1))
    return out


def stack_items(items: Sequence[dict]) -> dict:
    """Dataset items -> one batch: tensors stacked, other values (task strings) listed."""
    batch = {}
    for key, value in items[0].items():
        batch[key] = (
            torch.stack([it[key] for it in items])
            if isinstance(value, torch.Tensor)
            else [it[key] for it in items]
        )
    return batch


def batches(dataset, indices: Sequence[int], size: int) -> Iterator[dict]:
    """Batches of ``dataset[i]`` for ``indices``, ``size`` at a time."""
    for i in range(0, len(indices), size):
        yield stack_items([dataset[j] for j in indices[i : i + size]])
