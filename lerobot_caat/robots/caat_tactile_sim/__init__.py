"""Robot type ``caat_tactile_sim``: the caat_tactile MuJoCo suite as a LeRobot robot (docs/deploy.md).

Importing registers the config with LeRobot; the robot class (and MuJoCo) load when a robot is made.
"""

from lerobot_caat.robots.caat_tactile_sim.config_caat_tactile_sim import CaatTactileSimConfig
from lerobot_caat.robots.caat_tactile_sim.live_robots import connected_robot

__all__ = ["CaatTactileSimConfig", "connected_robot"]
