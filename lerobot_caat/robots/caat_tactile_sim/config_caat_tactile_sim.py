"""Robot config ``caat_tactile_sim``: ``--robot.type=caat_tactile_sim --robot.task=LiftBottle-v0``."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.robots.config import RobotConfig

from lerobot_caat.envs.constants import (
    DEFAULT_EPISODE_STEPS,
    MAX_TACTILE_RES,
    MIN_TACTILE_RES,
    TASK_NAMES,
    check_resolution,
    check_tactile_format,
)


@RobotConfig.register_subclass("caat_tactile_sim")
@dataclass(kw_only=True)
class CaatTactileSimConfig(RobotConfig):
    """A caat_tactile MuJoCo task driven as a robot by ``lerobot-record`` / ``lerobot-rollout`` (docs/deploy.md).

    Each ``send_action`` runs one 20 Hz control step of the task. When a task episode ends (success, failure
    or ``episode_length`` steps) its outcome is logged and the task restarts with the next seed.
    """

    # The caat_tactile task (see docs/envs.md).
    task: str = "LiftBottle-v0"
    # Task episode k (from 0) is reset with seed `seed + k`, the seeds `lerobot-eval --seed=<seed>` gives its
    # episodes one environment at a time.
    seed: int = 0
    # Control steps after which a task episode ends as a timeout. None: the task's default (150).
    episode_length: int | None = None
    # Front camera image size.
    observation_height: int = 96
    observation_width: int = 96
    # Tactile image size (taxel form: the taxel grid is half of it, in [12, 48] per side).
    tactile_height: int = 64
    tactile_width: int = 64
    # Start each task episode with the object in hand. None: the task's default.
    contact_at_start: bool | None = None
    # Per-pixel tactile noise (uint8 levels) and the std of its slow illumination drift per step.
    tactile_noise_std: float = 2.0
    tactile_drift_std: float = 0.15
    # "rgb": each pad as an (h, w, 3) GelSight-like camera image. "taxels": the taxel arrays, which a stock
    # robot can only record as named float columns of observation.state (needs `tactile_state_columns`).
    tactile_format: str = "rgb"
    # Taxel form only: touch as float columns `tactile.f<k>.p<ii>.<fx|fy|fz>` (finger k: 0 left, 1 right;
    # taxel ii in row-major order; fx, fy = shear x, y and fz = depth, in mm), the names the Paxini robot
    # plugin writes for its fingertips.
    tactile_state_columns: bool = False
    # Append each task episode's outcome as one JSON line to this file. None: only logged (and kept in
    # `CaatTactileSim.outcomes`).
    outcomes_path: str | None = None
    # Write each tactile sensor's no-contact reference here on connect (`<sensor>.png`; taxel form:
    # `<sensor>.npy`), the files of `--policy.reference_mode=image`. None: not written.
    tactile_reference_dir: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.task not in TASK_NAMES:
            raise ValueError(f"--robot.task={self.task!r} is unknown. Valid tasks: {list(TASK_NAMES)}.")
        check_resolution("--robot.observation_height", self.observation_height, 16, 1024)
        check_resolution("--robot.observation_width", self.observation_width, 16, 1024)
        check_resolution("--robot.tactile_height", self.tactile_height, MIN_TACTILE_RES, MAX_TACTILE_RES)
        check_resolution("--robot.tactile_width", self.tactile_width, MIN_TACTILE_RES, MAX_TACTILE_RES)
        check_tactile_format("--robot.tactile_format", self.tactile_format)
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(
                f"--robot.episode_length={self.episode_length} is invalid: expected >= 1 or None."
            )
        for name in ("tactile_noise_std", "tactile_drift_std"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"--robot.{name}={getattr(self, name)} is invalid: expected >= 0.")
        if self.tactile_state_columns and self.tactile_format != "taxels":
            raise ValueError(
                f"--robot.tactile_state_columns=true needs --robot.tactile_format=taxels (got "
                f"{self.tactile_format!r}): state columns carry taxel values; RGB tactile images are recorded "
                "as camera images."
            )
        if self.tactile_format == "taxels" and not self.tactile_state_columns:
            raise ValueError(
                "--robot.tactile_format=taxels needs --robot.tactile_state_columns=true: a stock LeRobot robot "
                "records float touch only as named observation.state columns (a (3, rows, cols) array is not "
                "a robot feature). Use --robot.tactile_format=rgb for tactile images."
            )

    @property
    def max_episode_steps(self) -> int:
        return self.episode_length or DEFAULT_EPISODE_STEPS

    @property
    def env_kwargs(self) -> dict:
        """Keyword arguments of :class:`~lerobot_caat.envs.tactile_env.CaatTactileEnv` for this robot."""
        return {
            "task": self.task,
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "tactile_height": self.tactile_height,
            "tactile_width": self.tactile_width,
            "contact_at_start": self.contact_at_start,
            "tactile_noise_std": self.tactile_noise_std,
            "tactile_drift_std": self.tactile_drift_std,
            "render_mode": None,
            "tactile_format": self.tactile_format,
        }
