"""Where a caat_act training step spends its time, on real batches of a collected dataset.

Builds the policy and processors exactly as ``lerobot-train`` does (``make_policy``, ``make_pre_post_processors``,
the dataset's stats and delta timestamps), then times over ``--steps`` steps: data loading, the preprocessor,
the forward pass split by module (forward hooks: camera ResNet, VAE encoder, CAAT tactile tokenizer
(encoder + reference + masking + detector), transformer encoder, decoder), and backward + optimizer step.

    python benchmarks/profile_train_step.py --dataset-root outputs/bench/data/LiftBottle-v0_150ep_seed0 \\
        --config configs/caat_act_cpu.json --batch 16 --steps 30 [--set use_tactile=false ...]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections import defaultdict
from pathlib import Path

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy, make_pre_post_processors

import lerobot_caat  # noqa: F401

MODULES = {
    "camera backbone": "model.backbone",
    "VAE encoder": "model.vae_encoder",
    "transformer encoder": "model.encoder",
    "decoder": "model.decoder",
}


def parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset-root", required=True)
    ap.add_argument("--config", default="configs/caat_act_cpu.json")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--set", nargs="*", default=[], help="policy field overrides, e.g. use_tactile=false")
    args = ap.parse_args()

    policy_json = json.loads(Path(args.config).read_text())["policy"]
    policy_type = policy_json.pop("type")
    for item in args.set:
        key, value = item.split("=", 1)
        policy_json[key] = parse_value(value)
    cfg = PreTrainedConfig.get_choice_class(policy_type)(**policy_json)
    meta = LeRobotDatasetMetadata("local/profile", root=args.dataset_root)
    delta = resolve_delta_timestamps(cfg, meta)
    ds = LeRobotDataset("local/profile", root=args.dataset_root, delta_timestamps=delta)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    optim = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    loader = torch.utils.data.DataLoader(
        ds, batch_size=args.batch, shuffle=True, num_workers=args.workers, drop_last=True
    )
    policy.train()

    forward_time: dict[str, float] = defaultdict(float)
    starts: dict[str, float] = {}
    for label, path in MODULES.items():
        try:
            module = policy.get_submodule(path)
        except AttributeError:
            continue
        module.register_forward_pre_hook(
            lambda m, a, label=label: starts.__setitem__(label, time.perf_counter())
        )
        module.register_forward_hook(
            lambda m, a, o, label=label: forward_time.__setitem__(
                label, forward_time[label] + time.perf_counter() - starts[label]
            )
        )

    caat = getattr(policy.model, "caat", None)
    if caat is not None:  # the tokenizer is called as a method, not through forward: wrap it
        tokenize = caat.tokenize

        def timed_tokenize(*args, **kwargs):
            start = time.perf_counter()
            out = tokenize(*args, **kwargs)
            forward_time["tactile tokenizer"] += time.perf_counter() - start
            return out

        caat.tokenize = timed_tokenize

    samples: dict[str, list[float]] = defaultdict(list)
    it = iter(loader)
    for step in range(args.warmup + args.steps):
        forward_time.clear()
        t0 = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        t1 = time.perf_counter()
        batch = pre(batch)
        t2 = time.perf_counter()
        loss, _ = policy.forward(batch)
        t3 = time.perf_counter()
        optim.zero_grad()
        loss.backward()
        optim.step()
        t4 = time.perf_counter()
        if step < args.warmup:
            continue
        samples["data loading (wait)"].append(t1 - t0)
        samples["preprocessor"].append(t2 - t1)
        samples["forward (total)"].append(t3 - t2)
        for label in (*MODULES, "tactile tokenizer"):
            if label in forward_time:
                samples[f"  forward: {label}"].append(forward_time[label])
        samples["backward + optimizer"].append(t4 - t3)
        samples["whole step"].append(t4 - t0)

    print(
        f"config {args.config} {' '.join(args.set)} batch {args.batch}, {args.steps} steps, "
        f"torch threads {torch.get_num_threads()}"
    )
    print("| part | median ms | share of step |")
    print("|---|---:|---:|")
    whole = statistics.median(samples["whole step"])
    for name, values in samples.items():
        med = statistics.median(values)
        print(f"| {name} | {med * 1000:.1f} | {med / whole:.0%} |")


if __name__ == "__main__":
    main()
