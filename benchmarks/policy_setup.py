"""Policies for the benchmark scripts, built from a config file as ``lerobot-train`` builds them."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy, make_pre_post_processors

import lerobot_caat  # noqa: F401  (registers the caat_* policy types)


def parse_value(text: str):
    """A ``--set key=value`` value: JSON where it parses (numbers, lists, booleans), else the string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def policy_fields(config_path: str | Path, overrides: list[str]) -> dict:
    """The ``policy`` section of a ``lerobot-train`` config file with ``key=value`` overrides applied."""
    fields = json.loads(Path(config_path).read_text())["policy"]
    for item in overrides:
        key, value = item.split("=", 1)
        fields[key] = parse_value(value)
    return fields


def build(fields: dict, meta: LeRobotDatasetMetadata, device: str | None = None):
    """``(config, policy, preprocessor)`` for ``fields`` (with ``type``) on a dataset's features and stats."""
    fields = dict(fields) if device is None else {**fields, "device": device}
    cfg = PreTrainedConfig.get_choice_class(fields.pop("type"))(**fields)
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    return cfg, policy, pre


def argument_parser(doc: str | None) -> argparse.ArgumentParser:
    """The options every policy benchmark takes: ``--dataset-root``, ``--config``, ``--batch``, ``--warmup``
    and ``--set key=value ...`` (policy field overrides)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset-root", required=True)
    ap.add_argument("--config", default="configs/caat_act_cpu.json")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--set", nargs="*", default=[], help="policy field overrides, e.g. use_tactile=false")
    return ap
