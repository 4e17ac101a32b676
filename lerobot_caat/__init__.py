"""lerobot_caat: CAAT (contact-aware attention scaling + dynamic tactile masking) for LeRobot.

Importing this package registers, with LeRobot:
- policy types ``caat_act`` (and the other backbones as they are installed);
- the processor step ``caat_tactile_processor``;
- the env type ``caat_tactile`` (MuJoCo tactile tasks; needs the ``sim`` extra to run).
LeRobot's CLIs import it automatically through the ``lerobot_policy_caat`` distribution.
"""

from lerobot_caat import processor  # noqa: F401  (registers caat_tactile_processor)
from lerobot_caat.policies.caat_act import CAATACTConfig
from lerobot_caat.policies.caat_diffusion import CAATDiffusionConfig  # noqa: F401

__version__ = "0.1.0"

__all__ = ["CAATACTConfig"]
