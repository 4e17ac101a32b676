"""Gymnasium registration of the caat_tactile tasks (cheap: no MuJoCo import)."""

from __future__ import annotations

import gymnasium as gym

GYM_NAMESPACE = "caat_tactile"
TASK_NAMES = ("LiftBottle-v0", "LiftCan-v0", "InsertTube-v0", "PutBottleInShelf-v0", "PullOutKey-v0")
DEFAULT_EPISODE_STEPS = 150
ACTION_DIM = 5
STATE_DIM = 7
MIN_TACTILE_RES = 16
MAX_TACTILE_RES = 256


def default_episode_steps(task: str) -> int:
    return DEFAULT_EPISODE_STEPS


def register_envs() -> None:
    """Register ``caat_tactile/<Task>`` ids with lazy string entry points (idempotent)."""
    for name in TASK_NAMES:
        env_id = f"{GYM_NAMESPACE}/{name}"
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="lerobot_caat.envs.tactile_env:CaatTactileEnv",
            max_episode_steps=default_episode_steps(name),
            kwargs={"task": name},
        )
