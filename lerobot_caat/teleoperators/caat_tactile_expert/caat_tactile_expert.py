"""The task's scripted expert as a LeRobot teleoperator of a ``caat_tactile_sim`` robot."""

from __future__ import annotations

import logging

from lerobot.teleoperators.teleoperator import Teleoperator
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from lerobot_caat.robots.caat_tactile_sim import connected_robot
from lerobot_caat.robots.caat_tactile_sim.caat_tactile_sim import ACTION_JOINTS
from lerobot_caat.teleoperators.caat_tactile_expert.config_caat_tactile_expert import CaatTactileExpertConfig

logger = logging.getLogger(__name__)


def expert_noise_seed(expert_seed: int, episode_seed: int) -> int:
    """The expert's noise seed in the task episode reset with ``episode_seed``."""
    return (expert_seed * 1_000_003 + episode_seed * 7919 + 12345) % (2**31)


class CaatTactileExpert(Teleoperator):
    """``get_action`` = the scripted expert's next action for the sim robot's current task episode.

    A new expert is made whenever the robot has started a new task episode (it restarts on its own when one
    ends), so the expert always plays the episode the robot is in. The robot is looked up in the
    process-local registry of connected sim robots (:mod:`lerobot_caat.robots.caat_tactile_sim.live_robots`)
    on the first action: ``lerobot-record`` connects the teleoperator before the robot.
    """

    config_class = CaatTactileExpertConfig
    name = "caat_tactile_expert"

    def __init__(self, config: CaatTactileExpertConfig):
        super().__init__(config)
        self.config = config
        self._connected = False
        self._expert = None
        self._expert_episode: tuple[int, int] | None = None  # (id of the robot, its episode index)

    @property
    def action_features(self) -> dict[str, type]:
        return {f"{j}.pos": float for j in ACTION_JOINTS}

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_calibrated(self) -> bool:
        return True

    def connect(self, calibrate: bool = True) -> None:
        if self._connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected.")
        self._connected = True

    def calibrate(self) -> None:
        """Nothing to calibrate."""

    def configure(self) -> None:
        """Nothing to configure."""

    def get_action(self) -> dict[str, float]:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self} is not connected: call connect() first.")
        robot = connected_robot(self.config.robot_id)
        episode = (id(robot), robot.episode_index)
        if self._expert_episode != episode:
            # Made at the episode's first step: experts read the reset state when they are built.
            seed = expert_noise_seed(self.config.expert_seed, robot.episode_seed)
            self._expert = robot.env.task_spec.make_expert(seed, touch_blind=self.config.touch_blind)
            self._expert_episode = episode
        action = self._expert.act()
        return {f"{j}.pos": float(v) for j, v in zip(ACTION_JOINTS, action, strict=True)}

    def send_feedback(self, feedback: dict) -> None:
        """The expert takes no feedback."""

    def disconnect(self) -> None:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        self._connected = False
        self._expert = self._expert_episode = None
