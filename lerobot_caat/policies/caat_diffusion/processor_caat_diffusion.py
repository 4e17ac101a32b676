"""Pre/post-processors of ``caat_diffusion``: Diffusion's stock pipeline plus the ``caat_tactile_processor`` step."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from lerobot_caat.policies.caat_diffusion.configuration_caat_diffusion import CAATDiffusionConfig
from lerobot_caat.processor.tactile_processor import make_caat_pre_post_processors


def make_caat_diffusion_pre_post_processors(
    config: CAATDiffusionConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> Batch -> caat_tactile_processor -> Device -> Normalize; Unnormalize -> cpu.

    Stock Diffusion uses ``make_default_pre_post_processors`` (the same steps without the tactile one);
    the stock step names are kept so ``lerobot-eval`` and fine-tuning overrides still apply.
    """
    return make_caat_pre_post_processors(config, dataset_stats)
