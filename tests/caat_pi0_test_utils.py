"""Helpers of the caat_pi0 tests and benchmark: a tiny offline tokenizer, tiny configs, stock tiny pi0."""

from __future__ import annotations

from pathlib import Path

import torch
from caat_test_utils import ACTION_DIM, CAM_SIZE, CAMERA_KEY, STATE_DIM, TACTILE_KEYS, TACTILE_SIZE, TINY_CAAT

from lerobot_caat.cli_args import cli_flags

# Tiny pi0 on CPU: Gemma width 64 x 2 layers, a 1-layer SigLIP on 32^2 cameras (16 tokens), 4-step chunks.
TINY_PI0_FIELDS = {
    "paligemma_variant": "gemma_tiny",
    "action_expert_variant": "gemma_tiny",
    "image_resolution": (CAM_SIZE, CAM_SIZE),
    "chunk_size": 4,
    "n_action_steps": 4,
    "max_state_dim": 8,
    "max_action_dim": 8,
    "num_inference_steps": 2,
    "tokenizer_max_length": 8,
    "device": "cpu",
    "push_to_hub": False,
}
TINY_CAAT_FIELDS = {"vision_variant": "siglip_tiny", **TINY_CAAT}


def tiny_cli_args(tokenizer: Path) -> list[str]:
    """`lerobot-train` flags for the tiny caat_pi0 (:data:`TINY_PI0_FIELDS` + :data:`TINY_CAAT_FIELDS`)."""
    return cli_flags("policy", {**TINY_PI0_FIELDS, **TINY_CAAT_FIELDS, "tokenizer_name": str(tokenizer)})


def make_tiny_tokenizer(folder: Path) -> Path:
    """A word-level fast tokenizer (ids < 64, so inside pi0's 257152 vocabulary) saved to ``folder``."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    words = [
        "lift",
        "the",
        "bottle",
        "insert",
        "tube",
        "pull",
        "out",
        "key",
        "place",
        "on",
        "shelf",
        "pick",
        "up",
    ]
    vocab = {
        "<pad>": 0,
        "<eos>": 1,
        "<bos>": 2,
        "<unk>": 3,
        **{w: i + 4 for i, w in enumerate(dict.fromkeys(words))},
    }
    backend = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=backend, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>", unk_token="<unk>"
    )
    folder.mkdir(parents=True, exist_ok=True)
    tokenizer.save_pretrained(str(folder))
    return folder


def features():
    """Dataset-like policy features: one camera, two tactile pads, a contact label, state and action."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {
        CAMERA_KEY: PolicyFeature(FeatureType.VISUAL, (3, CAM_SIZE, CAM_SIZE)),
        **{k: PolicyFeature(FeatureType.VISUAL, (3, TACTILE_SIZE, TACTILE_SIZE)) for k in TACTILE_KEYS},
        "observation.contact": PolicyFeature(FeatureType.STATE, (2,)),
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
    }
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    return inputs, outputs


def tiny_caat_config(tokenizer: Path, **overrides):
    from lerobot_caat.policies.caat_pi0 import CAATPI0Config

    inputs, outputs = features()
    fields = {**TINY_PI0_FIELDS, **TINY_CAAT_FIELDS, "tokenizer_name": str(tokenizer), **overrides}
    return CAATPI0Config(input_features=inputs, output_features=outputs, **fields)


def tiny_stock_pi0(seed: int = 0):
    """Stock LeRobot ``PI0Policy`` at the tiny size (cameras and state only)."""
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy

    from lerobot_caat.policies.caat_pi0.modeling_caat_pi0 import pi0_model_sizes

    inputs, outputs = features()
    inputs = {k: v for k, v in inputs.items() if k in (CAMERA_KEY, "observation.state")}
    fields = dict(TINY_PI0_FIELDS)
    variants = fields.pop("paligemma_variant"), fields.pop("action_expert_variant")
    config = PI0Config(input_features=inputs, output_features=outputs, **fields)
    # PI0Config only accepts released sizes; the tiny ones are built inside pi0_model_sizes.
    config.paligemma_variant, config.action_expert_variant = variants
    config.vision_variant = "siglip_tiny"
    torch.manual_seed(seed)
    with pi0_model_sizes(config):
        policy = PI0Policy(config)
    return policy


def raw_batch(batch_size: int = 2, seed: int = 0, contact: bool = True) -> dict:
    """A batch as the preprocessor receives it (CHW float in [0, 1]); tactile frames differ from a blank."""
    g = torch.Generator().manual_seed(seed)
    batch = {
        CAMERA_KEY: torch.rand(batch_size, 3, CAM_SIZE, CAM_SIZE, generator=g),
        "observation.state": torch.randn(batch_size, STATE_DIM, generator=g),
        "task": ["lift the bottle"] * batch_size,
    }
    for key in TACTILE_KEYS:
        frame = torch.full((batch_size, 3, TACTILE_SIZE, TACTILE_SIZE), 0.4)
        if contact:
            frame[:, :, 4:10, 4:10] = torch.rand(batch_size, 3, 6, 6, generator=g)
        batch[key] = frame
    return batch


def caat_param_names(policy) -> list[str]:
    return sorted(k for k in policy.state_dict() if k.startswith("model.caat."))
