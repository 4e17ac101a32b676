"""Post-hoc weight averaging of finished grid cells: the uniform average of a run's saved checkpoints in a
window of steps, evaluated on the cell's own comparison episodes, against the run's raw ranked checkpoints.

A probe for what a weight average would do to the checkpoint lottery without training again (the EMA of
``--policy.ema_decay`` needs new runs): the runs of a grid keep every checkpoint under ``work_dir/train``.

    python benchmarks/checkpoint_average.py --config benchmarks/grids/cpu_main.json \\
        --only LiftBottle-v0__concat_dtm LiftBottle-v0__caat_numerical_dtm --windows 600,900,1200 900,1200,1500

One JSON per (cell, window) under ``<results_dir>/<grid>/checkpoint_average/`` (never recomputed; delete it to
redo), then a table: each window's success, the mean of the run's ranked raw checkpoints on the same
episodes, their paired difference, and the spread between the two windows next to the spread between the
two raw checkpoints. Run it with the code the cells were trained with (``PYTHONPATH`` on a worktree of the
cells' commit) so that only the weights differ.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from harness.evaluate import evaluate, load_policy
from harness.grid import GridConfig
from harness.run import GridRunner, _git_commit, machine_description
from harness.stats import paired_difference

WEIGHTS = "model.safetensors"


def averaged_checkpoint(checkpoints: list[Path], out: Path) -> Path:
    """A ``pretrained_model`` folder whose weights are the uniform average of ``checkpoints``' (floating
    tensors; others, and every other file, from the last checkpoint)."""
    states = [load_file(str(c / WEIGHTS)) for c in checkpoints]
    averaged = {
        k: (torch.stack([s[k] for s in states]).mean(0) if v.is_floating_point() else v)
        for k, v in states[-1].items()
    }
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(checkpoints[-1], out, ignore=shutil.ignore_patterns(WEIGHTS))
    save_file({k: v.contiguous() for k, v in averaged.items()}, str(out / WEIGHTS))
    return out


def successes(episodes: list[dict]) -> dict[int, float]:
    return {e["seed"]: float(e["success"]) for e in episodes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True, help="the grid JSON whose finished cells to average")
    ap.add_argument("--only", nargs="*", default=[], help="cells whose id contains one of these")
    ap.add_argument(
        "--windows", nargs="+", required=True, help="comma-separated checkpoint steps, e.g. 900,1200,1500"
    )
    args = ap.parse_args()
    grid = GridConfig.from_json(args.config)
    runner = GridRunner(grid)
    windows = [[int(s) for s in w.split(",")] for w in args.windows]
    cells = [c for c in grid.cells() if runner.cell_path(c).exists()]
    cells = [c for c in cells if not args.only or any(o in c.cell_id for o in args.only)]
    if not cells:
        raise SystemExit(f"no finished cell of {grid.name} matches --only {args.only}")
    out_dir = Path(grid.results_dir) / grid.name / "checkpoint_average"
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for cell in cells:
        record = json.loads(runner.cell_path(cell).read_text())
        raw = {int(s): successes(v["episodes"]) for s, v in record["checkpoints"].items()}
        ranked = [int(s) for s in record["ranked_checkpoints"]]
        env_cfg = grid.env_config(cell.task, evaluation=True)
        seeds = grid.eval.seeds()
        results = {}
        for window in windows:
            tag = "_".join(str(s) for s in window)
            path = out_dir / f"{cell.cell_id}__avg_{tag}.json"
            if not path.exists():
                ckpts = [
                    runner.run_dir(cell) / "checkpoints" / f"{s:06d}" / "pretrained_model" for s in window
                ]
                missing = [str(c) for c in ckpts if not (c / WEIGHTS).is_file()]
                if missing:
                    raise FileNotFoundError(f"{cell.cell_id}: checkpoints to average are missing: {missing}")
                folder = averaged_checkpoint(
                    ckpts, Path(grid.work_dir) / "checkpoint_average" / cell.cell_id / tag
                )
                with tqdm(total=len(seeds), desc=f"{cell.cell_id} avg {tag}", unit="ep") as bar:
                    episodes, secs = evaluate(
                        load_policy(folder, env_cfg), env_cfg, seeds, grid.eval.batch_size, progress=bar
                    )
                path.write_text(
                    json.dumps(
                        {
                            "cell_id": cell.cell_id,
                            "grid": grid.name,
                            "window": window,
                            "git_commit": _git_commit(),
                            "machine": machine_description(),
                            "finished": datetime.now(UTC).isoformat(timespec="seconds"),
                            "eval_s": secs,
                            "episodes": [asdict(e) for e in episodes],
                        },
                        indent=1,
                    )
                )
            results[tuple(window)] = successes(json.loads(path.read_text())["episodes"])
        for window, avg in results.items():
            order = sorted(avg)
            raw_mean = [statistics.mean(raw[s][seed] for s in ranked) for seed in order]
            mean, lo, hi = paired_difference([avg[seed] for seed in order], raw_mean)
            rows.append(
                f"| {cell.cell_id} | {','.join(map(str, window))} | {100 * statistics.mean(avg.values()):.1f} | "
                f"{100 * statistics.mean(raw_mean):.1f} | {100 * mean:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] |"
            )
        if len(results) == 2:
            (wa, a), (wb, b) = results.items()
            spread_avg = 100 * (statistics.mean(b.values()) - statistics.mean(a.values()))
            spread_raw = 100 * (
                statistics.mean(raw[ranked[-1]].values()) - statistics.mean(raw[ranked[0]].values())
            )
            rows.append(
                f"| {cell.cell_id} | spread: later - earlier window {spread_avg:+.1f}, raw {ranked[-1]} - {ranked[0]} {spread_raw:+.1f} | | | |"
            )
    print("\n| cell | averaged checkpoints | averaged % | raw ranked mean % | averaged - raw (95%) |")
    print("|---|---|---:|---:|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
