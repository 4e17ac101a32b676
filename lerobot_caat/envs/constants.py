"""Every constant of the caat_tactile suite in one place (cheap to import: no MuJoCo)."""

from __future__ import annotations

import numpy as np

# --- Gymnasium registration and the LeRobot env config ---
GYM_NAMESPACE = "caat_tactile"
TASK_NAMES = ("LiftBottle-v0", "LiftCan-v0", "InsertTube-v0", "PutBottleInShelf-v0", "PullOutKey-v0")
DEFAULT_EPISODE_STEPS = 150
CAMERAS = ("front",)
TACTILE_SENSORS = ("tactile_left", "tactile_right")
ACTION_DIM = 5
STATE_DIM = 7
MIN_TACTILE_RES = 16
MAX_TACTILE_RES = 256

# --- Simulation and control ---
G = 9.81  # m/s^2
CONTROL_HZ = 20
PHYSICS_DT = 0.002
N_SUBSTEPS = int(round(1.0 / CONTROL_HZ / PHYSICS_DT))
MAX_GRIP_FORCE = 15.0  # N per finger at grip command 1.0
MAX_POS_STEP = 0.01  # m per control step
MAX_YAW_STEP = 0.1  # rad per control step
MAX_GRIP_STEP = 0.1  # grip command units per control step
FINGER_OPEN = 0.05  # pad face distance from the hand centre line when fully open (m)
PAD_HALF = (0.012, 0.015)  # pad half-size: horizontal, vertical (m)
GEL_OFFSET = 0.001  # tactile plate sits this far in front of the pad face: emulated gel thickness (m)
ACTION_LOW = np.array([-0.25, -0.25, 0.0, -np.pi / 2, -1.0], dtype=np.float32)
ACTION_HIGH = np.array([0.25, 0.25, 0.35, np.pi / 2, 1.0], dtype=np.float32)


def check_resolution(name: str, value: int, lo: int, hi: int) -> int:
    """An image side length in [lo, hi], or a ValueError naming the setting."""
    if not isinstance(value, int | np.integer) or isinstance(value, bool) or not lo <= int(value) <= hi:
        raise ValueError(f"{name}={value!r} is invalid: expected an integer in [{lo}, {hi}].")
    return int(value)
