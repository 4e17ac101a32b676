"""The caat_tactile MuJoCo suite as a LeRobot robot, the rehearsal stand-in for a real tactile robot.

Its features are those of a real visuo-tactile arm under stock LeRobot: joints as ``<joint>.pos`` floats,
the front camera and each tactile pad as ``(h, w, 3)`` camera images (or, in taxel form, touch as named
float columns of ``observation.state``, as the Paxini robot plugin writes them). ``lerobot-record`` and
``lerobot-rollout`` pace their loops in wall-clock time; each ``send_action`` runs one 20 Hz control step.
"""

from __future__ import annotations

import logging
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from lerobot_caat.envs.constants import (
    ACTION_HIGH,
    ACTION_LOW,
    CAMERAS,
    TACTILE_OBS_GROUP,
    TACTILE_SENSORS,
    taxel_grid,
)
from lerobot_caat.robots.caat_tactile_sim import live_robots
from lerobot_caat.robots.caat_tactile_sim.config_caat_tactile_sim import CaatTactileSimConfig
from lerobot_caat.robots.caat_tactile_sim.task_episodes import TaskEpisodeOutcome, TaskEpisodeTracker

logger = logging.getLogger(__name__)

# The env's `agent_pos`, in order, as robot joints (`<joint>.pos`); "grip" is the commanded grip.
STATE_JOINTS = ("x", "y", "z", "yaw", "finger_left", "finger_right", "grip")
# The env's 5-D absolute action, in order. The finger closures are read-only joints.
ACTION_JOINTS = ("x", "y", "z", "yaw", "grip")
READ_ONLY_JOINTS = tuple(j for j in STATE_JOINTS if j not in ACTION_JOINTS)
# Taxel form as state columns: one sensor with one "finger" per pad (Paxini's combined form).
STATE_COLUMN_SENSOR = "tactile"
# Paxini's per-taxel axes and the env's taxel channel each is (channels: depth, shear x, shear y in mm).
STATE_COLUMN_AXES = {"fx": 1, "fy": 2, "fz": 0}


def tactile_state_column_names(rows: int, cols: int) -> list[str]:
    """``tactile.f<k>.p<ii>.<fx|fy|fz>`` for pads k = 0 (left), 1 (right), taxels ii in row-major order."""
    return [
        f"{STATE_COLUMN_SENSOR}.f{k}.p{i:02d}.{axis}"
        for k in range(len(TACTILE_SENSORS))
        for i in range(rows * cols)
        for axis in STATE_COLUMN_AXES
    ]


class CaatTactileSim(Robot):
    """``--robot.type=caat_tactile_sim``: a caat_tactile task stepped by ``send_action``.

    A task episode ends at the task's success or failure or after ``episode_length`` steps; its outcome is
    logged (and appended to ``outcomes_path``), kept in :attr:`outcomes`, and the task restarts with the
    next seed, so a long rollout is a sequence of task episodes.
    """

    config_class = CaatTactileSimConfig
    name = "caat_tactile_sim"

    def __init__(self, config: CaatTactileSimConfig):
        super().__init__(config)
        self.config = config
        self.env = None  # the CaatTactileEnv, from connect() to disconnect()
        # The image streams, by name, as a camera robot lists them (LeRobot sizes its image writers by them).
        self.cameras = dict.fromkeys(self._image_shapes)
        self.episode_index = -1  # the running task episode (from 0)
        self.episode_seed: int | None = None
        self.total_steps = 0  # control steps since connect()
        self.last_info: dict[str, Any] = {}  # the env's info of the last reset or step
        self._tracker = TaskEpisodeTracker(config.outcomes_path)
        self._obs: dict[str, Any] | None = None
        self._target = np.zeros(len(ACTION_JOINTS), np.float32)
        self._warned_contact_start = False

    # ------------------------------------------------------------------ features
    @cached_property
    def _image_shapes(self) -> dict[str, tuple[int, int, int]]:
        c = self.config
        shapes = {cam: (c.observation_height, c.observation_width, 3) for cam in CAMERAS}
        if c.tactile_format == "rgb":
            shapes.update({s: (c.tactile_height, c.tactile_width, 3) for s in TACTILE_SENSORS})
        return shapes

    @cached_property
    def _state_column_names(self) -> list[str]:
        if not self.config.tactile_state_columns:
            return []
        return tactile_state_column_names(*taxel_grid(self.config.tactile_height, self.config.tactile_width))

    @cached_property
    def observation_features(self) -> dict[str, type | tuple]:
        """Joints, then the touch state columns (taxel form), then the camera and tactile images."""
        return {
            **{f"{j}.pos": float for j in STATE_JOINTS},
            **dict.fromkeys(self._state_column_names, float),
            **self._image_shapes,
        }

    @cached_property
    def action_features(self) -> dict[str, type]:
        return {f"{j}.pos": float for j in ACTION_JOINTS}

    # ------------------------------------------------------------------ lifecycle
    @property
    def is_connected(self) -> bool:
        return self.env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to calibrate in simulation."""

    def configure(self) -> None:
        """Nothing to configure in simulation."""

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected.")
        from lerobot_caat.envs.tactile_env import CaatTactileEnv

        live_robots.register(self)
        try:
            self.env = CaatTactileEnv(**self.config.env_kwargs)
            self.total_steps = 0
            self.episode_index = -1
            self._start_episode()
        except Exception:
            live_robots.unregister(self)
            self.env = None
            raise
        if self.config.tactile_reference_dir:
            self.write_tactile_reference(self.config.tactile_reference_dir)
        logger.info(f"{self} connected: {self.config.task}, seeds from {self.config.seed}.")

    def disconnect(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        if self._tracker.current is not None and self._tracker.current.steps > 0:
            self._tracker.finish("interrupted")
        self._tracker.current = None
        live_robots.unregister(self)
        self.env.close()
        self.env = None
        logger.info(f"{self} disconnected.")

    # ------------------------------------------------------------------ task episodes
    @property
    def outcomes(self) -> list[TaskEpisodeOutcome]:
        """The outcomes of the task episodes ended since this robot was built, in order."""
        return self._tracker.outcomes

    @property
    def episode_steps(self) -> int:
        """Control steps run in the current task episode."""
        return self._tracker.current.steps if self._tracker.current is not None else 0

    def tactile_reference(self) -> dict[str, np.ndarray]:
        """The no-contact reference per tactile sensor (noiseless, drift-free): uint8 (h, w, 3) images; taxel
        form: float32 zeros per taxel array and pad wrench."""
        self._require_connected()
        return self.env.tactile_reference()

    def _start_episode(self) -> None:
        self.episode_index += 1
        self.episode_seed = self.config.seed + self.episode_index
        self._obs, info = self.env.reset(seed=self.episode_seed)
        self.last_info = info
        state = self._obs["agent_pos"]
        self._target = np.asarray([state[STATE_JOINTS.index(j)] for j in ACTION_JOINTS], np.float32)
        self._tracker.start(
            self.config.task,
            self.episode_index,
            self.episode_seed,
            self.total_steps,
            info,
            self.env.task_spec.touch_metric,
        )
        if self._tracker.current.started_in_contact and not self._warned_contact_start:
            self._warned_contact_start = True
            logger.warning(
                "caat_tactile_sim %s: task episodes start in contact (object in hand). A policy with "
                "reference_mode='first_frame' takes its no-contact reference from the first observation after "
                "reset(), which is touched here: train and deploy it with --policy.reference_mode=image "
                "(reference images: --robot.tactile_reference_dir, or the collector's meta/tactile_reference).",
                self.config.task,
            )

    # ------------------------------------------------------------------ I/O
    def _require_connected(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected: call connect() first.")

    def get_observation(self) -> dict[str, Any]:
        """The observation after the last control step (or reset): joints, touch columns, images."""
        self._require_connected()
        obs = self._obs
        out: dict[str, Any] = {
            f"{j}.pos": float(v) for j, v in zip(STATE_JOINTS, obs["agent_pos"], strict=True)
        }
        if self._state_column_names:
            pads = [obs[f"{TACTILE_OBS_GROUP}.{s}"] for s in TACTILE_SENSORS]  # (3, rows, cols) each
            # (pads, taxels, axes) in the order of tactile_state_column_names
            values = np.stack([p.reshape(p.shape[0], -1)[list(STATE_COLUMN_AXES.values())].T for p in pads])
            out.update(zip(self._state_column_names, values.ravel().tolist(), strict=True))
        for name in self._image_shapes:
            out[name] = obs["pixels"][name]
        return out

    def send_action(self, action: dict[str, Any]) -> dict[str, float]:
        """Run one control step towards ``action`` (absolute ``<joint>.pos`` targets, clipped to the workspace).

        Joints missing from ``action`` keep their last target; the read-only finger joints are ignored (LeRobot
        sends observed ``.pos`` values back when it returns a robot to its start pose). Returns the action sent.
        """
        self._require_connected()
        keys = {f"{j}.pos" for j in ACTION_JOINTS}
        unknown = sorted(set(action) - keys - {f"{j}.pos" for j in READ_ONLY_JOINTS})
        if unknown:
            raise KeyError(
                f"caat_tactile_sim action keys {unknown} are unknown: expected a subset of {sorted(keys)}."
            )
        target = self._target.copy()
        for i, joint in enumerate(ACTION_JOINTS):
            if f"{joint}.pos" in action:
                target[i] = float(action[f"{joint}.pos"])
        if not np.isfinite(target).all():
            bad = [f"{j}.pos" for j, v in zip(ACTION_JOINTS, target, strict=True) if not np.isfinite(v)]
            raise ValueError(f"caat_tactile_sim action {bad} is not finite: {action}.")
        target = np.clip(target, ACTION_LOW, ACTION_HIGH).astype(np.float32)
        self._obs, _, terminated, _, info = self.env.step(target)
        self._target = target
        self.last_info = info
        self.total_steps += 1
        self._tracker.step(info)
        if info["is_success"]:
            end = "success"
        elif terminated:
            end = "failure"
        elif self.episode_steps >= self.config.max_episode_steps:
            end = "timeout"
        else:
            end = ""
        if end:
            self._tracker.finish(end)
            self._start_episode()
        return {f"{j}.pos": float(v) for j, v in zip(ACTION_JOINTS, target, strict=True)}

    def write_tactile_reference(self, folder: str | Path) -> dict[str, Path]:
        """Write each tactile sensor's no-contact reference to ``<folder>/<sensor>.png`` (taxel form:
        ``<name>.npy``), the files of ``--policy.reference_mode=image``; returns the paths by name."""
        from PIL import Image

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        paths = {}
        for name, reference in self.tactile_reference().items():
            if reference.dtype == np.uint8:
                paths[name] = folder / f"{name}.png"
                Image.fromarray(reference).save(paths[name])
            else:
                paths[name] = folder / f"{name}.npy"
                np.save(paths[name], reference)
        return paths
