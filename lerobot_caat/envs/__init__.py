"""MuJoCo visuo-tactile task suite for CAAT, registered as the LeRobot env type ``caat_tactile``.

Importing this package is cheap: it picks ``MUJOCO_GL`` (egl with an NVIDIA GPU, else osmesa, unless set),
registers the gymnasium ids ``caat_tactile/<Task>`` with lazy entry points and the LeRobot ``EnvConfig``
subclass. MuJoCo itself is imported only when an env is created.
"""

from lerobot_caat.envs._gl import configure_mujoco_gl

configure_mujoco_gl()

from lerobot_caat.envs.configuration_caat_tactile import CaatTactileEnvConfig  # noqa: E402
from lerobot_caat.envs.constants import GYM_NAMESPACE, TASK_NAMES  # noqa: E402
from lerobot_caat.envs.registry import register_envs  # noqa: E402

register_envs()

__all__ = ["CaatTactileEnvConfig", "GYM_NAMESPACE", "TASK_NAMES", "register_envs"]
