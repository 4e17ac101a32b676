"""Teleoperator type ``caat_tactile_expert``: the task's scripted expert drives a ``caat_tactile_sim`` robot."""

from lerobot_caat.teleoperators.caat_tactile_expert.config_caat_tactile_expert import CaatTactileExpertConfig

__all__ = ["CaatTactileExpertConfig"]
