"""What one AdamW step over a policy's parameters costs on CPU in torch's three implementations.

LeRobot 0.6.1's ``AdamWConfig.build`` calls ``torch.optim.AdamW(params, lr, betas, eps, weight_decay)``; on
CPU tensors torch then picks the single-tensor loop (its foreach default is for CUDA). ``fused=True`` has a
CPU kernel since torch 2.4. This times the three on the policy a config builds (random gradients, the
implementations alternating, medians over ``--steps`` steps after ``--warmup`` untimed ones).

    python benchmarks/bench_optimizer_step.py --dataset-root outputs/bench/data/LiftBottle-v0_150ep_seed0 \\
        [--config configs/caat_act_bench_cpu.json] [--steps 20] [--warmup 5] [--repeats 2]
"""

from __future__ import annotations

import statistics
import time

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from policy_setup import argument_parser, build, policy_fields

import lerobot_caat  # noqa: F401
from harness.run import cpu_label

IMPLEMENTATIONS = {
    "single tensor (LeRobot's on CPU)": {},
    "foreach": {"foreach": True},
    "fused": {"fused": True},
}


def main() -> None:
    ap = argument_parser(__doc__)
    ap.add_argument("--steps", type=int, default=20, help="timed steps per implementation and repeat")
    ap.set_defaults(warmup=5)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    meta = LeRobotDatasetMetadata("local/bench", root=args.dataset_root)
    _, policy, _ = build(policy_fields(args.config, args.set), meta)
    params = [p for p in policy.parameters() if p.requires_grad]
    for p in params:
        p.grad = torch.randn_like(p)
    times: dict[str, list[float]] = {name: [] for name in IMPLEMENTATIONS}
    for _ in range(args.repeats):
        for name, kwargs in IMPLEMENTATIONS.items():
            optimizer = torch.optim.AdamW(params, lr=1e-5, **kwargs)
            steps = []
            for _ in range(args.warmup + args.steps):
                start = time.perf_counter()
                optimizer.step()
                steps.append(time.perf_counter() - start)
            times[name].append(1000 * statistics.median(steps[args.warmup :]))
    print(
        f"# AdamW step, {cpu_label()}, torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"{args.config}: {len(params)} tensors, {sum(p.numel() for p in params) / 1e6:.1f} M parameters"
    )
    print("| implementation | step (ms, each repeat) |")
    print("|---|---|")
    for name, values in times.items():
        print(f"| {name} | {', '.join(f'{v:.1f}' for v in values)} |")


if __name__ == "__main__":
    main()
