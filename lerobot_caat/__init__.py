"""lerobot_caat: CAAT (contact-aware attention scaling + dynamic tactile masking) for LeRobot.

Importing this package registers, with LeRobot:
- policy types ``caat_act``, ``caat_diffusion`` and ``caat_pi0`` (the latter with the ``pi`` extra);
- the processor step ``caat_tactile_processor``;
- the env type ``caat_tactile`` (MuJoCo tactile tasks; needs the ``sim`` extra to run).
On LeRobot 0.6.x it also backports LeRobot 0.7's column-pruned delta queries to ``DatasetReader``, which
stop each sample's action chunk from decoding every camera image of the chunk's rows
(``lerobot_caat.datasets.delta_queries``; identical outputs; ``LEROBOT_CAAT_DELTA_QUERY_BACKPORT=0`` turns it off).
LeRobot's CLIs import it automatically through the ``lerobot_policy_caat`` distribution.
"""

from lerobot_caat import (
    envs,  # noqa: F401  (registers the caat_tactile env type; MuJoCo loads lazily)
    processor,  # noqa: F401  (registers caat_tactile_processor)
    robots,  # noqa: F401  (registers the caat_tactile_sim robot type; MuJoCo loads on connect)
    teleoperators,  # noqa: F401  (registers the caat_tactile_expert teleoperator type)
)
from lerobot_caat.datasets import delta_queries
from lerobot_caat.policies.caat_act import CAATACTConfig
from lerobot_caat.policies.caat_diffusion import CAATDiffusionConfig

try:  # caat_pi0 (registers with LeRobot's CLIs) needs the `pi` extra; the plugin imports without it.
    from lerobot_caat.policies.caat_pi0 import CAATPI0Config  # noqa: F401
except ImportError as _err:
    import logging

    logging.getLogger(__name__).debug("caat_pi0 is not available (install the `pi` extra): %s", _err)

delta_queries.install()

__version__ = "0.1.0"

__all__ = ["CAATACTConfig", "CAATDiffusionConfig"]
