"""How fast a LeRobot DataLoader feeds samples from a collected dataset, with and without the plugin's
backport of LeRobot 0.7's column-pruned delta queries (``lerobot_caat.datasets.delta_queries``).

This is the ceiling on samples/s a training run can reach when the model step is cheap (a GPU): the loader
alone, as ``lerobot-train`` builds it (``LeRobotDataset`` with the policy's action chunk as
``delta_timestamps``, shuffled, ``--workers`` processes). Each setting runs in a fresh process (the
backport is installed at import), alternating, ``--repeats`` times.

    python benchmarks/bench_data_loading.py --dataset-root outputs/bench/data/LiftBottle-v0_150ep_seed0 \\
        [--chunks 10 50] [--batch 16] [--batches 60] [--workers 2] [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time


def measure(root: str, chunk: int, batch: int, batches: int, workers: int) -> dict:
    """Samples/s of the loader and PNG decodes per sample (in this process, workers=0) for one setting."""
    import torch
    from datasets.features import image as hf_image
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    import lerobot_caat  # noqa: F401  (installs the backport unless LEROBOT_CAAT_DELTA_QUERY_BACKPORT=0)

    fps = LeRobotDatasetMetadata("local/bench", root=root).fps
    ds = LeRobotDataset(
        "local/bench", root=root, delta_timestamps={"action": [i / fps for i in range(chunk)]}
    )
    decodes, decode_example = [], hf_image.Image.decode_example

    def counting(self, value, token_per_repo_id=None):
        decodes.append(1)
        return decode_example(self, value, token_per_repo_id=token_per_repo_id)

    hf_image.Image.decode_example = counting
    for i in range(20):
        ds[i * 97 % len(ds)]
    hf_image.Image.decode_example = decode_example
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=batch,
        shuffle=True,
        num_workers=workers,
        drop_last=True,
        generator=torch.Generator().manual_seed(0),
    )
    it = iter(loader)
    next(it)  # worker start-up is not the steady rate
    start = time.perf_counter()
    for _ in range(batches):
        next(it)
    seconds = time.perf_counter() - start
    return {"samples_per_s": batches * batch / seconds, "decodes_per_sample": len(decodes) / 20}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset-root", required=True)
    ap.add_argument("--chunks", type=int, nargs="+", default=[10, 50], help="action chunk lengths")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--batches", type=int, default=60)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        print(json.dumps(measure(args.dataset_root, args.child, args.batch, args.batches, args.workers)))
        return

    from harness.run import cpu_label

    print(
        f"# data loading, {cpu_label()}, {os.cpu_count()} cores, batch {args.batch}, {args.workers} workers, "
        f"{args.batches} batches, {args.repeats} repeats, {args.dataset_root}"
    )
    print("| action chunk | delta query | PNG decodes / sample | loader samples/s (each repeat) | median |")
    print("|---:|---|---:|---|---:|")
    for chunk in args.chunks:
        runs: dict[str, list[dict]] = {"LeRobot 0.6.1's": [], "backport": []}
        for _ in range(args.repeats):
            for name, switch in (("LeRobot 0.6.1's", "0"), ("backport", "1")):
                out = subprocess.run(
                    [
                        sys.executable,
                        __file__,
                        "--dataset-root",
                        args.dataset_root,
                        "--child",
                        str(chunk),
                        "--batch",
                        str(args.batch),
                        "--batches",
                        str(args.batches),
                        "--workers",
                        str(args.workers),
                    ],
                    env={**os.environ, "LEROBOT_CAAT_DELTA_QUERY_BACKPORT": switch},
                    capture_output=True,
                    text=True,
                    check=True,
                )
                runs[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
        for name, results in runs.items():
            rates = [r["samples_per_s"] for r in results]
            print(
                f"| {chunk} | {name} | {results[0]['decodes_per_sample']:.0f} | "
                f"{', '.join(f'{r:.0f}' for r in rates)} | {statistics.median(rates):.0f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
