"""Does a trained tactile policy use touch? Offline, on held-out episodes of any LeRobot dataset.

Example::

    lerobot-caat-diagnose --policy.path=outputs/train/caat_act/checkpoints/last/pretrained_model \\
        --dataset.repo_id=local/my_data --dataset.root=outputs/data/my_data --output_dir=outputs/diagnose/my_run

Every chosen frame goes through the checkpoint's own processors, and the action chunk is predicted with the
recorded touch, with touch frozen at its no-contact reference and with touch shuffled across episodes (the
same sampling noise each time). Writes ``<output_dir>/touch_use.json`` (per-phase action changes, the
policy's error, detector agreement with the dataset's contact labels, DTM keep ratio, attention mass per
modality, the verdict and its rule, per-frame series) and ``<output_dir>/touch_use.png``, and prints a
one-line verdict: "uses touch" or "ignores touch" (:mod:`lerobot_caat.diagnosis`, docs/own_robot.md).

Episodes: by default those of the dataset the checkpoint was not trained on (its ``train_config.json``); all
of them for a checkpoint trained on another dataset. ``--episodes=[...]`` names them.
"""

# No `from __future__ import annotations`: draccus reads the real field types.
import logging
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig

import lerobot_caat  # noqa: F401  (registers the CAAT policy types and the processor step)

logger = logging.getLogger(__name__)


@dataclass
class DiagnoseDatasetConfig:
    # Repo id of the recorded dataset (a local name together with `root`).
    repo_id: str | None = None
    # Local folder. None: $HF_LEROBOT_HOME/<repo_id>.
    root: str | None = None


@dataclass
class DiagnoseConfig:
    # --policy.path=<checkpoint folder> (a `pretrained_model` folder of lerobot-train).
    policy: PreTrainedConfig | None = None
    # --dataset.repo_id=... --dataset.root=...: the recording to diagnose on.
    dataset: DiagnoseDatasetConfig = field(default_factory=DiagnoseDatasetConfig)
    # Episodes to diagnose on (at least 2: shuffled touch comes from another episode). None: those the
    # checkpoint was not trained on.
    episodes: list[int] | None = None
    # Every n-th frame of each episode.
    stride: int = 1
    # Frames per forward pass.
    batch_size: int = 32
    # Verdict threshold, in standard deviations of the recorded action: "uses touch" when an ablation moves
    # some action dimension by at least this much on average after first contact
    # (lerobot_caat.diagnosis.touch_use).
    threshold: float = 0.1
    # Seed of the sampling noise (diffusion / flow matching); the same noise serves the real and the
    # ablated touch.
    seed: int = 0
    # Where touch_use.json and touch_use.png are written.
    output_dir: str = "outputs/diagnose"
    # Observation key renames, as lerobot-eval's --rename_map.
    rename_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # As lerobot-eval: parse --policy.path again to load the checkpoint's config.
        policy_path = parser.get_path_arg("policy")
        if policy_path:
            self.policy = PreTrainedConfig.from_pretrained(
                policy_path, cli_overrides=parser.get_cli_overrides("policy") or []
            )
            self.policy.pretrained_path = Path(policy_path)
        if self.policy is None:
            raise ValueError("--policy.path=<checkpoint folder> is required.")
        if not self.dataset.repo_id:
            raise ValueError(
                "--dataset.repo_id=... is required (with --dataset.root=<folder> for a local one)."
            )

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


@parser.wrap()
def diagnose_main(cfg: DiagnoseConfig) -> dict:
    from lerobot.utils.utils import init_logging

    from lerobot_caat.diagnosis.report import diagnose_touch_use

    init_logging()
    report = diagnose_touch_use(
        cfg.policy,
        cfg.dataset.repo_id,
        cfg.dataset.root,
        cfg.output_dir,
        episodes=cfg.episodes,
        stride=cfg.stride,
        batch_size=cfg.batch_size,
        threshold=cfg.threshold,
        seed=cfg.seed,
        rename_map=cfg.rename_map,
    )
    print(report["verdict"]["line"])
    return report


def main() -> None:
    diagnose_main()


if __name__ == "__main__":
    main()
