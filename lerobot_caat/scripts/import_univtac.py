"""Import UniVTAC episode HDF5 files (one per episode) into a LeRobotDataset v3.

Example (a released task folder; the files store neither rate nor task)::

    lerobot-caat-import-univtac --input=data/univtac/insert_tube/clean \\
        --dataset.repo_id=local/univtac_insert_tube --dataset.root=outputs/data/univtac_insert_tube \\
        --fps=60 --task="insert the tube into the hole" --joint_dims=8

Both UniVTAC layouts are read (the released files and its current writer's, detected per file); the mapping
(cameras, tactile images, depth/marker, state, actions, contact labels, fps, task) and every option are
described in ``docs/univtac.md`` and :mod:`lerobot_caat.datasets.univtac`. At the end it prints, per task,
how many episodes start in contact and which reference mode to train them with, and writes no-contact
references to ``<root>/meta/tactile_reference/``; the settings and findings go to
``<root>/meta/caat_import.json``.
"""

import logging
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import parser

from lerobot_caat.datasets.univtac import UniVTACImportOptions, import_univtac, start_in_contact_report

logger = logging.getLogger(__name__)


@dataclass
class ImportDatasetConfig:
    """Where and how to write the dataset (as ``lerobot-caat-collect``'s ``--dataset.*``)."""

    # Repo id of the new dataset.
    repo_id: str = "local/univtac"
    # Local folder of the new dataset. None: $HF_LEROBOT_HOME/<repo_id>.
    root: str | None = None
    # False: lossless PNG images in parquet (default); True: AV1/H.264 video (lossy).
    video: bool = False
    # Threads that write the images.
    image_writer_threads: int = 4
    # Push the finished dataset to the Hub.
    push_to_hub: bool = False
    # Hub visibility when pushing.
    private: bool = False


@dataclass
class ImportUniVTACConfig(UniVTACImportOptions):
    # The dataset to write.
    dataset: ImportDatasetConfig = field(default_factory=ImportDatasetConfig)
    # Replace an existing dataset at `dataset.root` (refused otherwise).
    overwrite: bool = False


def run_import(cfg: ImportUniVTACConfig) -> Path:
    """Run the import; returns the dataset root."""
    from lerobot.utils.constants import HF_LEROBOT_HOME

    root = Path(cfg.dataset.root) if cfg.dataset.root else HF_LEROBOT_HOME / cfg.dataset.repo_id
    summary = import_univtac(
        cfg,
        repo_id=cfg.dataset.repo_id,
        root=root,
        video=cfg.dataset.video,
        image_writer_threads=cfg.dataset.image_writer_threads,
        overwrite=cfg.overwrite,
    )
    print(
        f"Dataset written to {root}: {len(summary.files)} episodes, {sum(summary.lengths)} frames at "
        f"{summary.fps} fps."
    )
    print(start_in_contact_report(summary, cfg.paths.sensors))
    if cfg.dataset.push_to_hub:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        LeRobotDataset(cfg.dataset.repo_id, root=root).push_to_hub(private=cfg.dataset.private)
    return root


@parser.wrap()
def import_main(cfg: ImportUniVTACConfig) -> Path:
    from lerobot.utils.utils import init_logging

    init_logging()
    return run_import(cfg)


def main() -> None:
    import_main()


if __name__ == "__main__":
    main()
