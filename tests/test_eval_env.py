"""End to end: collect 2 demos, train a tiny caat_act with lerobot-train, evaluate it with lerobot-eval."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import json  # noqa: E402
from pathlib import Path  # noqa: E402

from caat_test_utils import TINY_ACT_ARGS, run_cli  # noqa: E402

ENV_ARGS = [
    "--env.type=caat_tactile",
    "--env.task=LiftBottle-v0",
    "--env.observation_height=32",
    "--env.observation_width=32",
    "--env.tactile_height=16",
    "--env.tactile_width=16",
    "--env.episode_length=15",
]


def collect_lift_demos(root: Path, repo_id: str = "local/lift_tiny"):
    """Two scripted LiftBottle-v0 demos at the small sizes of ``ENV_ARGS``, with the real collector."""
    return run_cli(
        "lerobot-caat-collect",
        "--env.task=LiftBottle-v0",
        "--num_episodes=2",
        "--seed=0",
        "--num_workers=1",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *ENV_ARGS[2:6],
    )


def test_collect_train_eval(tmp_path):
    data = tmp_path / "data"
    collect_out = collect_lift_demos(data)
    out = tmp_path / "train"
    run_cli(
        "lerobot-train",
        "--policy.type=caat_act",
        "--dataset.repo_id=local/lift_tiny",
        f"--dataset.root={data}",
        f"--output_dir={out}",
        "--steps=2",
        "--batch_size=4",
        "--save_freq=2",
        "--log_freq=1",
        "--num_workers=0",
        "--wandb.enable=false",
        *TINY_ACT_ARGS,
    )
    ckpt = out / "checkpoints" / "000002" / "pretrained_model"
    assert (ckpt / "config.json").exists()
    ev = tmp_path / "eval"
    run_cli(
        "lerobot-eval",
        f"--policy.path={ckpt}",
        *ENV_ARGS,
        "--eval.n_episodes=2",
        "--eval.batch_size=1",
        "--policy.device=cpu",
        f"--output_dir={ev}",
    )
    assert "discarded" in collect_out.stdout
    assert (data / "meta" / "tactile_reference" / "tactile_left.png").exists()
    info = json.loads((ev / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    assert 0.0 <= overall["pc_success"] <= 100.0
    assert list((ev / "videos").rglob("*.mp4"))
