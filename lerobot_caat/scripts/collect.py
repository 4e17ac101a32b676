"""``lerobot-caat-collect``: scripted-expert demonstrations of a caat_tactile task into a LeRobotDataset.

Example::

    lerobot-caat-collect --env.task=LiftBottle-v0 --num_episodes=150 --seed=0 \\
        --dataset.repo_id=local/lift_bottle --dataset.root=outputs/data/lift_bottle

Only successful episodes are kept; an interrupted run resumes from its staged attempts, and re-running the
same command on a finished dataset does nothing. What is collected, and how:
:mod:`lerobot_caat.envs.collection`.
"""

from pathlib import Path

from lerobot_caat.envs._gl import configure_mujoco_gl

configure_mujoco_gl()

from lerobot.configs import parser  # noqa: E402

from lerobot_caat.envs.collection import CollectConfig, collect  # noqa: E402


@parser.wrap()
def collect_main(cfg: CollectConfig) -> Path:
    from lerobot.utils.utils import init_logging

    init_logging()
    return collect(cfg)


def main() -> None:
    collect_main()


if __name__ == "__main__":
    main()
