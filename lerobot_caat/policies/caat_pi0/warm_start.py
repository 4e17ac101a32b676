"""Turn a stock pi0 checkpoint into a ``caat_pi0`` starting checkpoint for a tactile dataset.

``lerobot-train --policy.pretrained_path=X`` loads the *processors* saved in ``X`` as well as its weights.
A stock pi0 checkpoint's preprocessor has no ``caat_tactile_processor`` step (and names the gated PaliGemma
tokenizer), so fine-tuning ``caat_pi0`` straight from it would feed raw tactile frames to the model. This
tool writes a checkpoint with the stock weights (CAAT modules newly initialised, readout blends at 0, so it
acts exactly like the stock pi0), ``caat_pi0``'s config and ``caat_pi0``'s processors built from the
dataset::

    python -m lerobot_caat.policies.caat_pi0.warm_start --pi0=lerobot/pi0_base \\
        --dataset.repo_id=<user>/<tactile dataset> --output_dir=outputs/pi0_base_caat \\
        [--policy.tokenizer_name=<local folder>] [--policy.<field>=<value> ...]
    lerobot-train --policy.path=outputs/pi0_base_caat --dataset.repo_id=... --peft.method_type=LORA ...
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig

from lerobot_caat.policies.caat_pi0.configuration_caat_pi0 import CAATPI0Config
from lerobot_caat.policies.caat_pi0.processor_caat_pi0 import make_caat_pi0_pre_post_processors

logger = logging.getLogger(__name__)


def _local_checkpoint(pi0: str) -> Path:
    if os.path.isdir(pi0):
        return Path(pi0)
    from huggingface_hub import snapshot_download

    return Path(snapshot_download(pi0, allow_patterns=["config.json", "model.safetensors"]))


def caat_config_from_pi0(pi0_dir: Path, overrides: list[str] | None = None) -> CAATPI0Config:
    """The stock checkpoint's pi0 settings as a ``caat_pi0`` config (features come from the dataset)."""
    config = json.loads((pi0_dir / "config.json").read_text())
    if config.get("type") not in ("pi0", "caat_pi0"):
        raise ValueError(f"{pi0_dir} holds a {config.get('type')!r} checkpoint, not pi0.")
    config.update(type="caat_pi0", input_features={}, output_features={})
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "config.json").write_text(json.dumps(config))
        caat_config = PreTrainedConfig.from_pretrained(tmp, cli_overrides=list(overrides or []))
    if not isinstance(caat_config, CAATPI0Config):
        raise TypeError(f"expected a CAATPI0Config, got {type(caat_config).__name__}")
    return caat_config


def make_warm_start_checkpoint(
    pi0: str,
    output_dir: str | Path,
    dataset_repo_id: str,
    dataset_root: str | Path | None = None,
    overrides: list[str] | None = None,
) -> Path:
    """Write ``output_dir`` (config, weights, processors) and return it.

    Args:
        pi0: a stock pi0 checkpoint (local folder or Hub repo id) in LeRobot's format.
        output_dir: where the ``caat_pi0`` checkpoint goes.
        dataset_repo_id, dataset_root: the tactile dataset (its features and normalisation statistics).
        overrides: ``caat_pi0`` config overrides as draccus flags, e.g. ``["--tokenizer_name=/tok"]``.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    pi0_dir = _local_checkpoint(pi0)
    config = caat_config_from_pi0(pi0_dir, overrides)
    config.pretrained_path = pi0_dir
    meta = LeRobotDatasetMetadata(dataset_repo_id, root=dataset_root)
    policy = make_policy(config, ds_meta=meta)  # loads the stock weights with the exact missing-key check
    preprocessor, postprocessor = make_caat_pi0_pre_post_processors(policy.config, meta.stats)
    policy.config.pretrained_path = None
    output_dir = Path(output_dir)
    policy.save_pretrained(output_dir)
    preprocessor.save_pretrained(output_dir)
    postprocessor.save_pretrained(output_dir)
    logger.info(
        "Wrote caat_pi0 warm start %s from %s (%d new CAAT tensors).",
        output_dir,
        pi0,
        len(policy.newly_initialized_keys),
    )
    return output_dir


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--pi0", required=True, help="stock pi0 checkpoint: local folder or Hub repo id")
    parser.add_argument("--dataset.repo_id", dest="repo_id", required=True)
    parser.add_argument("--dataset.root", dest="root", default=None)
    parser.add_argument("--output_dir", required=True)
    args, rest = parser.parse_known_args(argv)
    bad = [a for a in rest if not a.startswith("--policy.")]
    if bad:
        parser.error(f"unknown arguments {bad} (caat_pi0 fields are passed as --policy.<field>=<value>)")
    overrides = ["--" + a.removeprefix("--policy.") for a in rest]
    logging.basicConfig(level=logging.INFO)
    import lerobot_caat  # noqa: F401  (registers caat_pi0 and the processor step)

    make_warm_start_checkpoint(args.pi0, args.output_dir, args.repo_id, args.root, overrides)


if __name__ == "__main__":
    main()
