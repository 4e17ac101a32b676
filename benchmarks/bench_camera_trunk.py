"""What ACT's camera backbone costs per training step if its ResNet18 were cut after an earlier stage.

ACT builds its camera backbone as ``torchvision.models.resnet18(norm_layer=FrozenBatchNorm2d)`` and reads
``layer4`` through ``IntermediateLayerGetter`` (``lerobot/policies/act/modeling_act.py``, 0.6.1); ResNet18
is the smallest of its ``vision_backbone`` choices. This script builds the same module, from scratch as
the CPU presets train it, cut after ``layer4`` (ACT's), ``layer3`` or ``layer2``, and times forward,
backward and one AdamW update at the given batch and image sizes, the cuts interleaved per round
(``benchmarks/timing.py``). It answers whether a shallower trunk could make a CPU step short enough for a
smaller cell, before any config field is built for it.

    python benchmarks/bench_camera_trunk.py [--sizes 48 96] [--batch 16] [--rounds 20] [--warmup 5]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from timing import paired_ratio, run_interleaved
from torchvision.models import resnet18
from torchvision.models._utils import IntermediateLayerGetter
from torchvision.ops.misc import FrozenBatchNorm2d

from harness.run import cpu_label

CUTS = ("layer4", "layer3", "layer2")


def trunk_step(last_stage: str, size: int, batch: int) -> tuple[Callable[[], float], int, tuple[int, ...]]:
    """A timed training step of the trunk cut after ``last_stage``, its parameter count and feature shape."""
    trunk = IntermediateLayerGetter(
        resnet18(weights=None, norm_layer=FrozenBatchNorm2d), return_layers={last_stage: "feature_map"}
    )
    optimizer = torch.optim.AdamW(trunk.parameters(), lr=1e-4)
    images = torch.randn(batch, 3, size, size)
    with torch.no_grad():
        feature_shape = tuple(trunk(images[:1])["feature_map"].shape[1:])

    def step() -> float:
        start = time.perf_counter()
        trunk(images)["feature_map"].mean().backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        return time.perf_counter() - start

    return step, sum(p.numel() for p in trunk.parameters() if p.requires_grad), feature_shape


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[48, 96], help="square camera sizes (pixels)")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(
        f"# camera trunk cost, {cpu_label()}, {args.threads} threads, batch {args.batch}, "
        f"{args.rounds} rounds after {args.warmup} warm-up"
    )
    print(
        "| camera | cut after | trainable parameters | feature map | forward + backward + AdamW (median) "
        "| vs layer4 (paired) |"
    )
    print("|---|---|---:|---|---:|---:|")
    for size in args.sizes:
        steps, params, shapes = {}, {}, {}
        for cut in CUTS:
            steps[cut], params[cut], shapes[cut] = trunk_step(cut, size, args.batch)
        samples = run_interleaved(steps, rounds=args.rounds, warmup=args.warmup)
        for cut in CUTS:
            ratio, lo, hi = paired_ratio(samples[cut], samples["layer4"])
            print(
                f"| {size}x{size} | {cut} | {params[cut] / 1e6:.2f} M | {'x'.join(map(str, shapes[cut]))} "
                f"| {1000 * statistics.median(samples[cut]):.0f} ms | {ratio:.2f} [{lo:.2f}, {hi:.2f}] |",
                flush=True,
            )


if __name__ == "__main__":
    main()
