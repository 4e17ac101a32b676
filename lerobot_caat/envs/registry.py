"""Gymnasium registration of the caat_tactile tasks (cheap: no MuJoCo import)."""

from __future__ import annotations

import gymnasium as gym

from lerobot_caat.envs.constants import DEFAULT_EPISODE_STEPS, GYM_NAMESPACE, TASK_NAMES


def register_envs() -> None:
    """Register ``caat_tactile/<Task>`` ids with lazy string entry points (idempotent)."""
    for name in TASK_NAMES:
        env_id = f"{GYM_NAMESPACE}/{name}"
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="lerobot_caat.envs.tactile_env:CaatTactileEnv",
            max_episode_steps=DEFAULT_EPISODE_STEPS,
            kwargs={"task": name},
        )
