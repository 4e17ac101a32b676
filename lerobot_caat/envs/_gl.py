"""Headless OpenGL backend selection for MuJoCo.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is first imported, so this must run before that import,
in every process (including ``AsyncVectorEnv`` forkserver workers, which re-import the plugin).
"""

from __future__ import annotations

import logging
import os
import shutil
import sys

logger = logging.getLogger(__name__)


def _nvidia_gpu_present() -> bool:
    """Cheap check for an NVIDIA GPU (device node or driver tool), without importing CUDA."""
    return (
        os.path.exists("/dev/nvidia0")
        or os.path.exists("/proc/driver/nvidia/version")
        or bool(shutil.which("nvidia-smi"))
    )


def configure_mujoco_gl() -> str | None:
    """Set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) to ``egl`` on NVIDIA machines, else ``osmesa``.

    A value the user already set is respected. Returns the backend in effect (or ``None`` when MuJoCo was
    already imported with no backend chosen, in which case it is too late to choose one).
    """
    if "MUJOCO_GL" in os.environ:
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:
        logger.warning(
            "mujoco was imported before lerobot_caat.envs could set MUJOCO_GL; rendering may fail."
        )
        return None
    backend = "egl" if _nvidia_gpu_present() else "osmesa"
    os.environ["MUJOCO_GL"] = backend
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend
