"""Pre/post-processors of ``caat_act``: ACT's stock pipeline plus the ``caat_tactile_processor`` step."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from lerobot_caat.policies.caat_act.configuration_caat_act import CAATACTConfig
from lerobot_caat.processor.tactile_processor import make_caat_pre_post_processors


def make_caat_act_pre_post_processors(
    config: CAATACTConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> Batch -> caat_tactile_processor -> Device -> Normalize; Unnormalize -> cpu."""
    return make_caat_pre_post_processors(config, dataset_stats)
