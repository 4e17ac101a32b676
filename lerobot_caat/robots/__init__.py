"""LeRobot robot types of the plugin: ``caat_tactile_sim`` (registered on import)."""

from lerobot_caat.robots import caat_tactile_sim  # noqa: F401  (registers the caat_tactile_sim robot type)
