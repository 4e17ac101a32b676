"""Discovery shim: LeRobot imports every distribution named ``lerobot_policy_*``; this pulls in CAAT."""

import lerobot_caat  # noqa: F401
