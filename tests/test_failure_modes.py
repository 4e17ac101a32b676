"""benchmarks/failure_modes.py on a tiny synthetic grid: exact outcome and per-bin rates with their Wilson
intervals, the plot, errors, and the shelf height it recomputes checked against the real env."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import failure_modes  # noqa: E402

SEEDS = list(range(100000, 100010))


def episode(seed: int, outcome: str, **metrics) -> dict:
    success = outcome == "success"
    failure = "" if outcome in ("success", "timeout") else outcome
    return {"seed": seed, "success": success, "steps": 10, "failure": failure, "metrics": metrics}


def write_cell(results: Path, grid: str, task: str, method: str, seed: int, checkpoints: dict) -> None:
    """One cell file as the benchmark harness writes it (the fields the report reads)."""
    cell = {
        "cell": {"task": task, "method": method, "demos": 100, "seed": seed},
        "method_label": {"camera_only": "Camera only", "concat_dtm": "Concat + DTM"}[method],
        "ranked_checkpoints": list(checkpoints),
        "checkpoints": {step: {"episodes": eps} for step, eps in checkpoints.items()},
    }
    folder = results / grid / "cells"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{task}__{method}__100demos__seed{seed}.json").write_text(json.dumps(cell))


# Required grip force per env seed: the first four seeds below 1 N, then 1-2 N, 2-4 N and 4-7.5 N.
FORCES = [0.3, 0.5, 0.7, 0.9, 1.5, 1.8, 3.0, 3.5, 5.0, 7.0]


@pytest.fixture
def results(tmp_path) -> Path:
    root = tmp_path / "results"
    lift = "LiftBottle-v0"
    # camera_only, one training seed, one ranked checkpoint: 4 success, 3 crushed, 1 dropped, 2 timeouts.
    outcomes = ["crushed", "crushed", "crushed", "success", "success", "dropped", "success", "success"]
    outcomes += ["timeout", "timeout"]
    eps = [episode(s, o, required_grip_force=f) for s, o, f in zip(SEEDS, outcomes, FORCES, strict=True)]
    write_cell(root, "tiny", lift, "camera_only", 1000, {"20": eps})
    # concat_dtm, two training seeds of two ranked checkpoints each (40 episodes); seed 1001's unranked
    # checkpoint "10" would add 10 crushes if it were counted.
    light_crush = [
        episode(s, "crushed" if f < 1 else "success", required_grip_force=f)
        for s, f in zip(SEEDS, FORCES, strict=True)
    ]
    all_success = [episode(s, "success", required_grip_force=f) for s, f in zip(SEEDS, FORCES, strict=True)]
    write_cell(root, "tiny", lift, "concat_dtm", 1000, {"10": light_crush, "20": all_success})
    write_cell(root, "tiny", lift, "concat_dtm", 1001, {"20": light_crush, "30": all_success})
    cell = json.loads((root / "tiny" / "cells" / f"{lift}__concat_dtm__100demos__seed1001.json").read_text())
    cell["checkpoints"]["10"] = {"episodes": [episode(s, "crushed", required_grip_force=1.0) for s in SEEDS]}
    (root / "tiny" / "cells" / f"{lift}__concat_dtm__100demos__seed1001.json").write_text(json.dumps(cell))
    # The shelf task: pressed on every shelf above 60 mm (its height comes from the env seed).
    shelf = [
        episode(
            s,
            "pressed" if failure_modes.shelf_height(s) > 0.06 else "success",
            release_gap=0.0,
            press_depth=0.0,
        )
        for s in SEEDS
    ]
    write_cell(root, "tiny", "PutBottleInShelf-v0", "camera_only", 1000, {"20": shelf})
    return root


def run(results: Path, out: Path, *grids: str) -> str:
    failure_modes.main(
        [
            "--results_dir",
            str(results),
            "--grids",
            *grids,
            "--out_md",
            str(out / "fm.md"),
            "--out_png",
            str(out / "fm.png"),
        ]
    )
    return (out / "fm.md").read_text()


def test_tables_give_exact_rates_and_wilson_intervals(results, tmp_path):
    md = run(results, tmp_path / "out", "tiny")
    assert "python benchmarks/failure_modes.py --grids tiny" in md and "![failure modes](fm.png)" in md
    lines = md.splitlines()
    # Outcomes: success first, failures by pooled frequency, timeouts last; Wilson [0.168, 0.687] for 4/10.
    assert "| method | seeds | episodes | success % | crushed % | dropped % | timeout % |" in lines
    assert "| Camera only | 1 | 10 | 40.0 [17, 69] | 30.0 [11, 60] | 10.0 [2, 40] | 20.0 [6, 51] |" in lines
    # concat_dtm pools both seeds' ranked checkpoints only: 4 light crushes in each of 2 of 4 checkpoints.
    assert "| Concat + DTM | 2 | 40 | 80.0 [65, 90] | 20.0 [10, 35] | 0.0 [0, 9] | 0.0 [0, 9] |" in lines
    # crushed by required grip force: bins [0, 1), [1, 2), [2, 4), [4, 7.5] hold 4, 2, 2, 2 of the 10 seeds.
    header = "| method | 0-1 N (40% of episodes) | 1-2 N (20% of episodes) | 2-4 N (20% of episodes) | 4-7.5 N (20% of episodes) |"
    crushed = lines.index(
        header, lines.index("`crushed` by required grip force, % of the episodes in each bin [95% Wilson]:")
    )
    assert lines[crushed + 2] == "| Camera only | 75.0 [30, 95] | 0.0 [0, 66] | 0.0 [0, 66] | 0.0 [0, 66] |"
    assert lines[crushed + 3] == "| Concat + DTM | 50.0 [28, 72] | 0.0 [0, 32] | 0.0 [0, 32] | 0.0 [0, 32] |"
    success = lines.index(header, crushed + 1)
    assert (
        lines[success + 2] == "| Camera only | 25.0 [5, 70] | 50.0 [9, 91] | 100.0 [34, 100] | 0.0 [0, 66] |"
    )
    # The shelf: pressed exactly on the shelves above 60 mm; the 10 seeds' shelves are 75.5, 73.3, 72.5, 77.3,
    # 33.3, 53.7, 75.4, 68.9, 64.8 and 36.8 mm high.
    assert [round(1000 * failure_modes.shelf_height(s), 1) for s in SEEDS[:3]] == [75.5, 73.3, 72.5]
    shelf = lines.index(
        "| method | 30-45 mm (20% of episodes) | 45-60 mm (10% of episodes) | 60-75 mm (40% of episodes) "
        "| 75-90 mm (30% of episodes) |",
        lines.index("`pressed` by shelf height, % of the episodes in each bin [95% Wilson]:"),
    )
    assert (
        lines[shelf + 2] == "| Camera only | 0.0 [0, 66] | 0.0 [0, 79] | 100.0 [51, 100] | 100.0 [44, 100] |"
    )
    assert (tmp_path / "out" / "fm.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_inputs_name_what_is_wrong(results, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"`--grids` takes grid names.*\['tiny'\]"):
        run(results, tmp_path / "out", "nope")
    cell_path = results / "tiny" / "cells" / "LiftBottle-v0__camera_only__100demos__seed1000.json"
    cell = json.loads(cell_path.read_text())
    cell["checkpoints"]["20"]["episodes"][0]["metrics"]["required_grip_force"] = 9.0
    cell_path.write_text(json.dumps(cell))
    with pytest.raises(ValueError, match=r"required grip force of env seed 100000 is 9 N, outside the bins"):
        run(results, tmp_path / "out", "tiny")


def test_shelf_height_is_the_real_envs():
    """The shelf height the report recomputes from the env seed is the one the real env draws."""
    pytest.importorskip("mujoco")
    from lerobot_caat.envs.tactile_env import CaatTactileEnv

    small = {"observation_height": 32, "observation_width": 32, "tactile_height": 16, "tactile_width": 16}
    env = CaatTactileEnv("PutBottleInShelf-v0", **small)
    try:
        for seed in (0, 7, 100000, 100123):
            env.reset(seed=seed)
            assert env.task_spec.shelf_h == failure_modes.shelf_height(seed)
    finally:
        env.close()
