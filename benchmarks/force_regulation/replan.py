"""How often a policy replans during contact, and what it does to the light bottles: one checkpoint, the same
seeds, several ``n_action_steps`` (and ACT's temporal ensembling), no retraining.

The force-regulation analysis (docs/results/force_regulation.md, finding (c)) found that a 10-step chunk commits
the grip before the bottle's weight shows in touch. Executing fewer steps of each chunk lets the policy react to
touch sooner at inference only. Each setting runs on the same seeds with the harness's ``evaluate`` (LeRobot's
``lerobot-eval`` rollout, every episode's final ``info`` kept), so the settings pair up episode by episode.

    python benchmarks/force_regulation/replan.py --policy_path=<pretrained_model> --episodes=200 \
        --seed=20000 --n_action_steps 10 2 --output_dir=outputs/force_regulation/replan

Several ``--policy_path`` values (a grid cell's ranked checkpoints) pool their episodes, as the grid's success
does; the settings then pair up by (checkpoint, seed).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: the harness

from harness.evaluate import episode_rows_once, evaluate, load_policy  # noqa: E402
from harness.run import cpu_label  # noqa: E402
from harness.stats import paired_difference, wilson_interval  # noqa: E402
from lerobot_caat.envs.configuration_caat_tactile import CaatTactileEnvConfig  # noqa: E402

# A bottle is light when its grip needs less than this (docs/results/force_regulation.md).
LIGHT_FORCE_N = 1.0


def pct(k: int, n: int) -> str:
    lo, hi = wilson_interval(k, n)
    return f"{k}/{n} = {100 * k / max(n, 1):.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def episode_key(row: dict) -> tuple[int, int]:
    return row.get("checkpoint", 0), row["seed"]


def summary(rows: list[dict]) -> dict[str, str]:
    light = [r for r in rows if r["required_grip_force"] < LIGHT_FORCE_N]
    return {
        "success": pct(sum(r["success"] for r in rows), len(rows)),
        "crushed": pct(sum(r["failure"] == "crushed" for r in rows), len(rows)),
        "light bottles crushed": pct(sum(r["failure"] == "crushed" for r in light), len(light)),
        "light bottles lifted": pct(sum(r["success"] for r in light), len(light)),
    }


def paired(rows: list[dict], baseline: list[dict]) -> dict[str, str]:
    """Points of success, crushes and light-bottle crushes against ``baseline`` on the same seeds (95%)."""
    mine = {episode_key(r): r for r in rows}
    base = {episode_key(r): r for r in baseline}
    seeds = sorted(base)
    light = [s for s in seeds if base[s]["required_grip_force"] < LIGHT_FORCE_N]
    out = {}
    for name, chosen, value in (
        ("success", seeds, lambda r: float(r["success"])),
        ("crushed", seeds, lambda r: float(r["failure"] == "crushed")),
        ("light bottles crushed", light, lambda r: float(r["failure"] == "crushed")),
    ):
        mean, lo, hi = paired_difference([value(mine[s]) for s in chosen], [value(base[s]) for s in chosen])
        out[name] = f"{100 * mean:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy_path", required=True, nargs="+", help="one or more pretrained_model folders")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=20000)
    ap.add_argument("--n_action_steps", type=int, nargs="+", default=[10, 2])
    ap.add_argument(
        "--temporal_ensemble_coeff", type=float, default=None, help="also run ACT with temporal ensembling"
    )
    ap.add_argument("--task", default="LiftBottle-v0")
    ap.add_argument(
        "--tactile_format", default=None, help="the env's --env.tactile_format (default: the env's)"
    )
    ap.add_argument("--batch_size", type=int, default=1)
    ap.add_argument("--output_dir", required=True)
    args = ap.parse_args()
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    env_overrides = {} if args.tactile_format is None else {"tactile_format": args.tactile_format}
    env_cfg = CaatTactileEnvConfig(task=args.task, **env_overrides)
    seeds = list(range(args.seed, args.seed + args.episodes))
    settings = [(f"n_action_steps={n}", {"n_action_steps": n}) for n in args.n_action_steps]
    if args.temporal_ensemble_coeff is not None:
        coeff = args.temporal_ensemble_coeff
        settings.append(
            (f"temporal ensembling {coeff}", {"n_action_steps": 1, "temporal_ensemble_coeff": coeff})
        )
    table, differences, baseline = {}, {}, None
    for name, overrides in settings:

        def run(checkpoint: str, index: int, name: str = name, overrides: dict = overrides) -> list[dict]:
            loaded = load_policy(checkpoint, env_cfg, overrides=overrides)  # as lerobot-eval --policy.*
            loaded.policy.reset()
            with tqdm(total=len(seeds), desc=name, unit="episode") as bar:
                results, seconds = evaluate(loaded, env_cfg, seeds, args.batch_size, progress=bar)
            print(f"{name} ({checkpoint}): {len(results)} episodes in {seconds:.0f} s")
            return [
                {
                    "seed": r.seed,
                    "success": r.success,
                    "failure": r.failure,
                    "required_grip_force": r.metrics.get("required_grip_force", float("nan")),
                    **({"checkpoint": index} if len(args.policy_path) > 1 else {}),
                }
                for r in results
            ]

        stem = name.replace(" ", "_").replace("=", "")
        rows = []
        for index, checkpoint in enumerate(args.policy_path):
            suffix = f"__checkpoint{index}" if len(args.policy_path) > 1 else ""
            path = out / f"{stem}{suffix}.jsonl"
            rows += episode_rows_once(path, seeds, lambda c=checkpoint, i=index: run(c, i))
        table[name] = summary(rows)
        if baseline is None:
            baseline = (name, rows)
        else:
            differences[name] = paired(rows, baseline[1])
    header = ["setting", *next(iter(table.values()))]
    named = ", ".join(f"`{p}`" for p in args.policy_path)
    checkpoints = (
        f"checkpoint {named}" if len(args.policy_path) == 1 else f"checkpoints {named}, episodes pooled"
    )
    lines = [
        f"Measured {time.strftime('%Y-%m-%d')} on {cpu_label()}, {os.cpu_count()} cores, torch {torch.__version__}; "
        f"{checkpoints}; {args.task}, seeds {seeds[0]}-{seeds[-1]} for every setting; 95% Wilson intervals.",
        "",
        "| " + " | ".join(header) + " |",
        "| " + " | ".join("---" for _ in header) + " |",
        *("| " + " | ".join([name, *cells.values()]) + " |" for name, cells in table.items()),
    ]
    if differences:
        columns = list(next(iter(differences.values())))
        lines += [
            "",
            f"Minus `{baseline[0]}` on the same seeds, points (95% intervals paired over episodes):",
            "",
            "| setting | " + " | ".join(columns) + " |",
            "| --- | " + " | ".join("---" for _ in columns) + " |",
            *("| " + " | ".join([name, *cells.values()]) + " |" for name, cells in differences.items()),
        ]
    (out / "replan.md").write_text("\n".join(lines) + "\n")
    (out / "replan.json").write_text(json.dumps({"settings": table, "paired": differences}, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
