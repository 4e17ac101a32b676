"""LeRobot env config ``caat_tactile``: ``--env.type=caat_tactile --env.task=LiftBottle-v0``."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_caat.envs.constants import (
    ACTION_DIM,
    CAMERAS,
    DEFAULT_EPISODE_STEPS,
    GYM_NAMESPACE,
    MAX_TACTILE_RES,
    MIN_TACTILE_RES,
    STATE_DIM,
    TACTILE_OBS_GROUP,
    TACTILE_SENSORS,
    TASK_NAMES,
    WRENCH_SENSORS,
    check_resolution,
    check_tactile_format,
    taxel_grid,
)

__all__ = ["CAMERAS", "TACTILE_SENSORS", "WRENCH_SENSORS", "CaatTactileEnvConfig"]


@EnvConfig.register_subclass("caat_tactile")
@dataclass
class CaatTactileEnvConfig(EnvConfig):
    """MuJoCo visuo-tactile gripper tasks (see ``docs/envs.md``).

    Observations: ``observation.images.front`` (camera), ``observation.images.tactile_left`` /
    ``tactile_right`` (GelSight-like RGB), ``observation.state`` (7-D). Action: absolute EE target
    ``(x, y, z, yaw)`` + absolute grip command (5-D). With ``tactile_format="taxels"`` the tactile images are
    replaced by ``observation.tactile.tactile_left`` / ``tactile_right`` (float32 (3, rows, cols), mm) and
    ``observation.tactile.wrench_left`` / ``wrench_right`` (float32 (6,), N and N m).
    """

    task: str | None = "LiftBottle-v0"
    fps: int = 20
    episode_length: int | None = None  # None: the task's default (150 steps)
    observation_height: int = 96
    observation_width: int = 96
    tactile_height: int = 64
    tactile_width: int = 64
    contact_at_start: bool | None = None  # None: the task's default
    tactile_noise_std: float = 2.0
    tactile_drift_std: float = 0.15
    render_mode: str = "rgb_array"
    visualization_height: int = 256
    visualization_width: int = 256
    # render() (lerobot-eval's episode videos) shows the two tactile images and each pad's contact state in a
    # panel beside the camera view (frames become visualization_width + visualization_height // 2 wide).
    # Measured: +0.5 ms per frame on top of the 2.1 ms scene render at 256x256 (a step is ~6 ms), so on by
    # default; false gives the camera view alone (docs/visualisation.md).
    render_tactile: bool = True
    # How touch is emitted: "rgb" = GelSight-like images (observation.images.tactile_*); "taxels" = the raw
    # taxel arrays (depth and shear, mm) and each pad's contact wrench (observation.tactile.*), docs/envs.md.
    tactile_format: str = "rgb"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.task not in TASK_NAMES:
            raise ValueError(f"--env.task={self.task!r} is unknown. Valid tasks: {list(TASK_NAMES)}.")
        check_resolution("--env.observation_height", self.observation_height, 16, 1024)
        check_resolution("--env.observation_width", self.observation_width, 16, 1024)
        check_resolution("--env.tactile_height", self.tactile_height, MIN_TACTILE_RES, MAX_TACTILE_RES)
        check_resolution("--env.tactile_width", self.tactile_width, MIN_TACTILE_RES, MAX_TACTILE_RES)
        check_tactile_format("--env.tactile_format", self.tactile_format)
        if self.fps != 20:
            raise ValueError(f"--env.fps={self.fps} is invalid: caat_tactile runs its controller at 20 Hz.")
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(f"--env.episode_length={self.episode_length} is invalid: expected >= 1 or None.")
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
            f"{OBS_IMAGES}.front": PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3)
            ),
        }
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE}
        for k in CAMERAS:
            self.features_map[f"{OBS_IMAGES}.{k}"] = f"{OBS_IMAGES}.{k}"
        if self.tactile_format == "rgb":
            for s in TACTILE_SENSORS:
                self.features[f"{OBS_IMAGES}.{s}"] = PolicyFeature(
                    type=FeatureType.VISUAL, shape=(self.tactile_height, self.tactile_width, 3)
                )
                self.features_map[f"{OBS_IMAGES}.{s}"] = f"{OBS_IMAGES}.{s}"
            return
        # Taxel form: keyed by the raw observation key ("tactile.<name>", as "agent_pos" is) because
        # --eval.recording looks raw observations up by these keys; features_map gives the policy key
        # "observation.tactile.<name>", the name preprocess_observation passes them through under. STATE is the
        # type LeRobot gives such float features of a dataset.
        shapes = {s: (3, *taxel_grid(self.tactile_height, self.tactile_width)) for s in TACTILE_SENSORS}
        shapes.update({w: (6,) for w in WRENCH_SENSORS})
        for name, shape in shapes.items():
            raw = f"{TACTILE_OBS_GROUP}.{name}"
            self.features[raw] = PolicyFeature(type=FeatureType.STATE, shape=shape)
            self.features_map[raw] = f"observation.{raw}"

    @property
    def package_name(self) -> str:
        return "lerobot_caat.envs"

    @property
    def gym_id(self) -> str:
        return f"{GYM_NAMESPACE}/{self.task}"

    @property
    def max_episode_steps(self) -> int:
        return self.episode_length or DEFAULT_EPISODE_STEPS

    @property
    def gym_kwargs(self) -> dict:
        return {
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "tactile_height": self.tactile_height,
            "tactile_width": self.tactile_width,
            "contact_at_start": self.contact_at_start,
            "tactile_noise_std": self.tactile_noise_std,
            "tactile_drift_std": self.tactile_drift_std,
            "render_mode": self.render_mode,
            "visualization_height": self.visualization_height,
            "visualization_width": self.visualization_width,
            "render_tactile": self.render_tactile,
            "tactile_format": self.tactile_format,
            "max_episode_steps": self.max_episode_steps,
        }
