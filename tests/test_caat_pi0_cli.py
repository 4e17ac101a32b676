"""caat_pi0 through LeRobot's real ``lerobot-train`` CLI: full training then loading with the saved processors
and acting, and a stock pi0 warm start fine-tuned with LoRA (``--peft.method_type=LORA``)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

pytest.importorskip("transformers")
pytest.importorskip("peft")

from caat_pi0_test_utils import caat_param_names, raw_batch, tiny_cli_args, tiny_stock_pi0  # noqa: E402
from caat_test_utils import TACTILE_KEYS, lerobot_train  # noqa: E402

import lerobot_caat  # noqa: E402, F401
from lerobot_caat.policies.caat_pi0.modeling_caat_pi0 import CAATPI0Policy  # noqa: E402

# caat_pi0 fields a stock pi0 config.json lacks (or that the tiny tests change), passed to the warm start.
WARM_START_FIELDS = {
    "vision_variant",
    "tokenizer_name",
    "tactile_image_size",
    "tactile_patch_size",
    "tactile_encoder_dim",
    "contact_detector_channels",
}


def train(dataset, tokenizer: Path, out: Path, *extra: str, steps: int = 2) -> tuple[Path, str]:
    ckpt, proc = lerobot_train("caat_pi0", dataset, out, *tiny_cli_args(tokenizer), *extra, steps=steps)
    return ckpt, proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def cli_checkpoint(tactile_dataset, tokenizer, tmp_path_factory) -> Path:
    ckpt, log = train(tactile_dataset, tokenizer, tmp_path_factory.mktemp("pi0") / "out")
    assert re.search(r"step:2 .*contact_loss:[0-9.]+ .*caat_blend:", log), log[-3000:]
    return ckpt


# ------------------------------------------------------------------------------------------------
# Real CLI
# ------------------------------------------------------------------------------------------------
def test_lerobot_train_then_from_pretrained_processors_and_select_action(cli_checkpoint, tokenizer):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    config = json.loads((cli_checkpoint / "config.json").read_text())
    assert config["type"] == "caat_pi0" and config["paligemma_variant"] == "gemma_tiny"
    assert config["tokenizer_name"] == str(tokenizer)
    assert sorted(config["tactile_features"]) == TACTILE_KEYS
    assert "observation.contact" not in config["input_features"]
    steps = [
        s["registry_name"]
        for s in json.loads((cli_checkpoint / "policy_preprocessor.json").read_text())["steps"]
    ]
    assert steps == [
        "rename_observations_processor",
        "to_batch_processor",
        "pi0_new_line_processor",
        "tokenizer_processor",
        "caat_tactile_processor",
        "device_processor",
        "relative_actions_processor",
        "normalizer_processor",
    ]
    reloaded = PreTrainedConfig.from_pretrained(cli_checkpoint)
    assert type(reloaded).__name__ == "CAATPI0Config" and reloaded.vision_variant == "siglip_tiny"

    policy = CAATPI0Policy.from_pretrained(cli_checkpoint)
    assert policy.newly_initialized_keys == []
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(cli_checkpoint))
    for episode in range(2):
        policy.reset()
        for t in range(5):  # chunk 4: the second chunk is predicted at t=4
            obs = {k: v[0] for k, v in raw_batch(1, seed=10 * episode + t).items()}
            action = postprocessor(policy.select_action(preprocessor(obs)))
            assert action.shape == (1, 4) and torch.isfinite(action).all()


def test_stock_pi0_warm_start_then_lerobot_train_lora(tactile_dataset, tokenizer, tmp_path):
    """Stock pi0 -> warm-start checkpoint (caat_pi0 processors) -> real `lerobot-train --peft.method_type=LORA`."""
    from safetensors import safe_open

    from lerobot_caat.policies.caat_pi0.warm_start import main as warm_start

    tiny_stock_pi0(seed=4).save_pretrained(tmp_path / "stock")
    repo_id, root = tactile_dataset
    caat_flags = [a for a in tiny_cli_args(tokenizer) if a.split("=")[0].split(".")[-1] in WARM_START_FIELDS]
    warm_start(
        [f"--pi0={tmp_path / 'stock'}", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}"]
        + [f"--output_dir={tmp_path / 'warm'}", *caat_flags]
    )
    warm = CAATPI0Policy.from_pretrained(tmp_path / "warm")
    assert warm.newly_initialized_keys == [] and torch.all(warm.model.caat.readout_blend.weight == 0)
    steps = [
        s["registry_name"]
        for s in json.loads((tmp_path / "warm" / "policy_preprocessor.json").read_text())["steps"]
    ]
    assert "caat_tactile_processor" in steps

    ckpt, log = train(
        tactile_dataset,
        tokenizer,
        tmp_path / "lora",
        f"--policy.pretrained_path={tmp_path / 'warm'}",
        "--peft.method_type=LORA",
        "--peft.r=4",
    )
    with safe_open(str(ckpt / "adapter_model.safetensors"), framework="pt") as f:
        keys = list(f.keys())
    caat = sorted(k.removeprefix("base_model.model.") for k in keys if ".caat." in k)
    assert caat == caat_param_names(warm)  # every CAAT tensor is fully trained and saved with the adapter
    assert any("lora_A" in k for k in keys)
    learnable = int(re.search(r"num_learnable_params=(\d+)", log).group(1))
    total = int(re.search(r"num_total_params=(\d+)", log).group(1))
    assert learnable < total / 100
