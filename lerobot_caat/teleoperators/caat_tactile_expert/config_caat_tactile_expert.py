"""Teleoperator config ``caat_tactile_expert``: the task's scripted expert drives a ``caat_tactile_sim`` robot."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.teleoperators.config import TeleoperatorConfig


@TeleoperatorConfig.register_subclass("caat_tactile_expert")
@dataclass(kw_only=True)
class CaatTactileExpertConfig(TeleoperatorConfig):
    """``--teleop.type=caat_tactile_expert``: plays the scripted expert of the connected sim robot's task.

    The expert reads the simulator's privileged state, so it only drives a ``caat_tactile_sim`` robot of the
    same process (``lerobot-record``, ``lerobot-rollout``), found by ``robot_id``.
    """

    # The --robot.id of the caat_tactile_sim robot to drive. None: the only one connected in the process.
    robot_id: str | None = None
    # The touch-blind expert (constant grip, no touch feedback; diagnostics only).
    touch_blind: bool = False
    # Seed of the expert's action noise in task episode k: derived from `expert_seed` and the episode's
    # reset seed, so the same robot seeds give the same demonstrations.
    expert_seed: int = 0
