"""Where a caat_act training step spends its time, on real batches of a collected dataset.

Builds the policy and processors exactly as ``lerobot-train`` does (``make_policy``, ``make_pre_post_processors``,
the dataset's stats and delta timestamps), then times over ``--steps`` steps: data loading, the preprocessor,
the forward pass split by module (forward hooks: camera ResNet, VAE encoder, CAAT tactile tokenizer
(encoder + reference + masking + detector), transformer encoder, decoder), and backward + optimizer step.

    python benchmarks/profile_train_step.py --dataset-root outputs/bench/data/LiftBottle-v0_150ep_seed0 \\
        --config configs/caat_act_cpu.json --batch 16 --steps 30 [--set use_tactile=false ...]
"""

from __future__ import annotations

import statistics
import time
from collections import defaultdict

import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from policy_setup import argument_parser, build, policy_fields

import lerobot_caat  # noqa: F401

MODULES = {
    "camera backbone": "model.backbone",
    "VAE encoder": "model.vae_encoder",
    "transformer encoder": "model.encoder",
    "decoder": "model.decoder",
}


def main() -> None:
    ap = argument_parser(__doc__)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()

    meta = LeRobotDatasetMetadata("local/profile", root=args.dataset_root)
    cfg, policy, pre = build(policy_fields(args.config, args.set), meta)
    ds = LeRobotDataset(
        "local/profile", root=args.dataset_root, delta_timestamps=resolve_delta_timestamps(cfg, meta)
    )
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

        # A packed batch with padding runs the encoder's layers on its real tokens (not through its forward).
        from lerobot_caat.policies.caat_act import modeling_caat_act

        encode_real_tokens = modeling_caat_act.encode_real_tokens

        def timed_encode_real_tokens(*args):
            start = time.perf_counter()
            out = encode_real_tokens(*args)
            forward_time["transformer encoder"] += time.perf_counter() - start
            return out

        modeling_caat_act.encode_real_tokens = timed_encode_real_tokens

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
