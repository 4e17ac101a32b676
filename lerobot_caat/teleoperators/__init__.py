"""LeRobot teleoperator types of the plugin: ``caat_tactile_expert`` (registered on import)."""

from lerobot_caat.teleoperators import caat_tactile_expert  # noqa: F401  (registers caat_tactile_expert)
