"""Benchmark harness end to end: tactile ablation wrappers on real MuJoCo, and `benchmarks/run_grid.py` over a
tiny grid (real lerobot-caat-collect, real lerobot-train, LeRobot's rollout) through submitit's debug executor."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from caat_test_utils import CLI_ENV, TINY_ACT, TINY_CAAT  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

from harness.evaluate import EpisodeInfoRecorder, TactileAblation  # noqa: E402
from lerobot_caat.envs.configuration_caat_tactile import TACTILE_SENSORS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SMALL_ENV = {"observation_height": 32, "observation_width": 32, "tactile_height": 16, "tactile_width": 16}


def _env():
    from lerobot_caat.envs.tactile_env import CaatTactileEnv

    return CaatTactileEnv(task="LiftBottle-v0", **SMALL_ENV)


def test_frozen_ablation_shows_only_the_no_contact_reference_and_keeps_the_rest():
    plain, frozen = _env(), EpisodeInfoRecorder(TactileAblation(_env(), "frozen", 500_000))
    obs_p, _ = plain.reset(seed=3)
    obs_f, _ = frozen.reset(seed=3)
    reference = plain.tactile_reference()
    expert = plain.task_spec.make_expert(0)  # acts on the real observations, so it grasps the bottle
    touched = False
    for _ in range(40):
        action = expert.act(obs_p)
        obs_p, *_, info_p = plain.step(action)
        obs_f, *_, info_f = frozen.step(action)
        for s in TACTILE_SENSORS:
            np.testing.assert_array_equal(obs_f["pixels"][s], reference[s])
            touched |= bool(np.abs(obs_p["pixels"][s].astype(int) - reference[s]).max() > 40)
        np.testing.assert_array_equal(obs_f["pixels"]["front"], obs_p["pixels"]["front"])
        np.testing.assert_array_equal(obs_f["agent_pos"], obs_p["agent_pos"])
    assert touched, "the real sensor never touched: the test would not tell frozen from real"
    assert frozen.steps == 40 and frozen.last_info["peak_grip_force"] == info_p["peak_grip_force"]
    assert info_f.keys() == info_p.keys()


def test_shuffled_ablation_replays_another_episodes_touch():
    from lerobot_caat.envs.collection import expert_seed, run_expert_episode

    donor = run_expert_episode(_env(), 7 + 100, expert_seed(7 + 100, 0), 150)["arrays"]
    shuffled = TactileAblation(_env(), "shuffled", 100)
    obs, _ = shuffled.reset(seed=7)
    n = len(donor[TACTILE_SENSORS[0]])
    hold = np.concatenate([obs["agent_pos"][:4], [-0.5]]).astype(np.float32)
    for t in range(n + 3):
        for s in TACTILE_SENSORS:
            np.testing.assert_array_equal(obs["pixels"][s], donor[s][min(t, n - 1)])
        obs, *_ = shuffled.step(hold)
    with pytest.raises(ValueError, match="ablation mode must be"):
        TactileAblation(_env(), "blurred", 0)


@pytest.mark.parametrize("mode", ["frozen", "shuffled"])
def test_ablations_replace_the_taxel_forms_arrays_and_wrenches(mode):
    from lerobot_caat.envs.collection import expert_seed, run_expert_episode
    from lerobot_caat.envs.constants import WRENCH_SENSORS
    from lerobot_caat.envs.tactile_env import CaatTactileEnv

    def env():
        return CaatTactileEnv(task="LiftBottle-v0", tactile_format="taxels", **SMALL_ENV)

    names = (*TACTILE_SENSORS, *WRENCH_SENSORS)
    donor = run_expert_episode(env(), 7 + 100, expert_seed(7 + 100, 0), 150)["arrays"]
    plain, ablated = env(), TactileAblation(env(), mode, 100)
    obs_p, _ = plain.reset(seed=7)
    obs_a, _ = ablated.reset(seed=7)
    reference, expert = plain.tactile_reference(), plain.task_spec.make_expert(0)
    touched = False
    for t in range(40):
        for s in names:
            expected = reference[s] if mode == "frozen" else donor[s][min(t, len(donor[s]) - 1)]
            np.testing.assert_array_equal(obs_a[f"tactile.{s}"], expected)
            touched |= bool(np.abs(obs_p[f"tactile.{s}"] - expected).max() > 0.1)
        np.testing.assert_array_equal(obs_a["pixels"]["front"], obs_p["pixels"]["front"])
        np.testing.assert_array_equal(obs_a["agent_pos"], obs_p["agent_pos"])
        action = expert.act(obs_p)
        obs_p, *_ = plain.step(action)
        obs_a, *_ = ablated.step(action)
    assert touched, "the ablated arrays never differed from the real ones: the test would not tell them apart"


def _grid(tmp_path: Path) -> Path:
    overrides = {k: v for k, v in {**TINY_ACT, **TINY_CAAT}.items() if k != "push_to_hub"}
    grid = {
        "name": "tiny",
        "policy_config": str(ROOT / "configs/caat_act_bench_cpu.json"),
        "policy_overrides": overrides,
        "env": SMALL_ENV,
        "tasks": ["LiftBottle-v0"],
        "methods": ["camera_only", "caat_numerical_dtm"],
        "demos": [2],
        "train_seeds": [5],
        "steps": 4,
        "batch_size": 4,
        "save_freq": 2,
        "rank_checkpoints": 1,
        "num_workers": 0,
        "collect": {"num_episodes": 3, "seed": 0},
        "eval": {"n_episodes": 4, "batch_size": 2, "ablation_episodes": 2, "episode_length": 12},
        "results_dir": str(tmp_path / "results"),
        "work_dir": str(tmp_path / "work"),
        "figures_dir": str(tmp_path / "figures"),
    }
    path = tmp_path / "grid.json"
    path.write_text(json.dumps(grid))
    return path


def test_a_cell_is_refused_before_it_starts_when_the_disk_is_too_full(tmp_path):
    from harness.run import main as bench

    grid = _grid(tmp_path)
    with pytest.raises(
        RuntimeError, match=r"GB free under the grid's work_dir .*work \(--min_free_gb=1e\+12\)"
    ):
        bench([f"--config={grid}", "--min_free_gb=1e12"])
    assert not (tmp_path / "work" / "data").exists() and not (tmp_path / "work" / "train").exists()


def test_bench_cli_fills_the_grid_resumably_and_reports(tmp_path, capsys):
    """The documented command (`python benchmarks/run_grid.py`, from the repository root) fills the grid; the
    later runs call its `main` in this process (same code, no second interpreter start-up), except
    `lerobot-train`, which the harness always runs as a subprocess."""
    from harness.run import main as bench

    grid = _grid(tmp_path)
    out = subprocess.run(
        [sys.executable, "benchmarks/run_grid.py", f"--config={grid}", "--launcher=debug"],
        cwd=ROOT,
        env={**os.environ, **CLI_ENV},
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert out.returncode == 0, f"run_grid.py failed:\n{out.stdout[-4000:]}\n{out.stderr[-8000:]}"
    cells = tmp_path / "results" / "tiny" / "cells"
    files = [
        cells / "LiftBottle-v0__camera_only__2demos__seed5.json",
        cells / "LiftBottle-v0__caat_numerical_dtm__2demos__seed5.json",
    ]
    assert sorted(cells.glob("*.json")) == sorted(files)
    camera, caat = (json.loads(f.read_text()) for f in files)
    for cell in (camera, caat):
        assert cell["ranked_checkpoints"] == ["4"] and list(cell["checkpoints"]) == ["4"]
        assert set(cell["timings"]) == {"collect_s", "train_s", "eval_s"}
        assert cell["machine"]["cpu_count"] and cell["git_commit"]
        assert cell["machine"]["cpu_model"] and cell["machine"]["mujoco"]
        assert "--dataset.episodes=[0,1]" in cell["train_command"]
        for ck in cell["checkpoints"].values():
            seeds = [e["seed"] for e in ck["episodes"]]
            assert seeds == list(range(100_000, 100_004))  # the same, disjoint seeds for every method
            assert all("grip_force_ratio" in e["metrics"] and e["steps"] <= 12 for e in ck["episodes"])
    assert "--policy.use_tactile=false" in camera["train_command"]
    assert camera["ablations"] == {}
    assert set(caat["ablations"]) == {"frozen", "shuffled"}
    assert [e["seed"] for e in caat["ablations"]["frozen"]["episodes"]] == [100_000, 100_001]
    assert "Paired differences" in out.stdout

    results = tmp_path / "results" / "tiny"
    md = (results / "results.md").read_text()
    assert "CAAT (numerical) + DTM" in md and "Camera + state (no touch)" in md and "frozen" in md
    # One collector run for the task: the other cell finds the finished collection in-process.
    logs = [(tmp_path / "work" / "train" / "tiny" / f"{f.stem}.log").read_text() for f in files]
    assert sum("lerobot-caat-collect --env.task" in log for log in logs) == 1
    collection = json.loads(
        (results / "collections" / "LiftBottle-v0_cam32x32_tac16x16_3ep_seed0.json").read_text()
    )
    assert collection["episodes"] == 3 and collection["seconds"] > 0
    assert "training samples/s" in md and "LiftBottle-v0_cam32x32_tac16x16_3ep_seed0" in md
    assert (results / "results.csv").read_text().startswith("task,demos,method,seeds,episodes,success")
    figures = tmp_path / "figures" / "tiny"
    for name in ("success_by_task.png", "touch_use.png", "tactile_ablations.png"):
        assert (figures / name).stat().st_size > 1000

    # A finished cell is never recomputed.
    mtimes = [f.stat().st_mtime_ns for f in files]
    capsys.readouterr()
    bench([f"--config={grid}", "--dry_run"])
    assert "2 of 2 cells done" in capsys.readouterr().out
    bench([f"--config={grid}"])
    assert [f.stat().st_mtime_ns for f in files] == mtimes

    # An interrupted training run continues from its last checkpoint (lerobot-train --resume=true), also when
    # the final checkpoint was cut short mid-write (a full disk): `last` still points at the step before.
    train = tmp_path / "work" / "train" / "tiny" / files[1].stem / "checkpoints"
    weights = train / "000004" / "pretrained_model" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    (train / "last").unlink()
    (train / "last").symlink_to("000002")
    files[1].unlink()
    bench([f"--config={grid}", "--only", "caat_numerical"])
    resumed = json.loads(files[1].read_text())
    assert load_file(weights) and (train / "last").resolve() == (train / "000004").resolve()
    log = (tmp_path / "work" / "train" / "tiny" / f"{files[1].stem}.log").read_text()
    assert "--resume=true" in log
    assert resumed["ranked_checkpoints"] == ["4"] and resumed["train_resumed"] is True
    assert caat["train_resumed"] is False

    # The learning curve: the other checkpoints are evaluated on the same seeds and appended.
    bench([f"--config={grid}", "--curve"])
    curved = json.loads(files[0].read_text())
    assert list(curved["checkpoints"]) == ["2", "4"] and curved["ranked_checkpoints"] == ["4"]
    assert curved["checkpoints"]["4"] == camera["checkpoints"]["4"]
    assert [e["seed"] for e in curved["checkpoints"]["2"]["episodes"]] == list(range(100_000, 100_004))
    assert (figures / "learning_curve.png").stat().st_size > 1000

    # A shorter grid of the same cells evaluates this grid's runs instead of training them again
    # (`train_runs_from`): no learning-rate schedule, so checkpoint 2 of the 4-step run is the 2-step run.
    from harness.grid import Cell, GridConfig
    from harness.run import GridRunner

    def derived(name: str, **changes) -> tuple[dict, Path]:
        """Another grid file: this grid with ``changes``."""
        config = {**json.loads(grid.read_text()), "name": name, **changes}
        path = tmp_path / f"grid_{name}.json"
        path.write_text(json.dumps(config))
        return config, path

    def dry_run(path: Path) -> str:
        capsys.readouterr()
        bench([f"--config={path}", "--dry_run"])
        return capsys.readouterr().out

    short, short_grid = derived("tiny_short", steps=2, train_runs_from=["tiny"])
    assert dry_run(short_grid).count("(evaluates grid tiny's training run)") == 2
    bench([f"--config={short_grid}", "--only", "camera_only"])
    reused = json.loads((tmp_path / "results" / "tiny_short" / "cells" / files[0].name).read_text())
    assert (
        reused["trained_by"]["grid"] == "tiny"
        and reused["trained_by"]["train_command"] == camera["train_command"]
    )
    assert reused["timings"]["train_s"] == 0 and reused["ranked_checkpoints"] == ["2"]
    assert "--steps=2" in reused["train_command"] and reused["config"]["steps"] == 2
    assert [e["seed"] for e in reused["checkpoints"]["2"]["episodes"]] == list(range(100_000, 100_004))
    assert [e["success"] for e in reused["checkpoints"]["2"]["episodes"]] == [
        e["success"] for e in curved["checkpoints"]["2"]["episodes"]
    ]
    assert not (tmp_path / "work" / "train" / "tiny_short" / files[0].stem).exists()  # nothing trained
    cell = Cell("LiftBottle-v0", "camera_only", 2, 5)
    # Not this cell's run: another setting, a run shorter than the budget, a learning-rate schedule.
    for changes in ({"policy_overrides": {**short["policy_overrides"], "optimizer_lr": 3e-4}}, {"steps": 6}):
        _, other = derived("tiny_other", **{"train_runs_from": ["tiny"], "steps": 2, **changes})
        assert GridRunner(GridConfig.from_json(other)).reusable_run(cell) is None, changes
    config = tmp_path / "work" / "train" / "tiny" / files[0].stem / "checkpoints" / "000002"
    config = config / "pretrained_model" / "train_config.json"
    scheduled = json.loads(config.read_text())
    scheduled["scheduler"] = {"type": "cosine_decay_with_warmup", "num_decay_steps": 4}
    config.write_text(json.dumps(scheduled))
    assert GridRunner(GridConfig.from_json(short_grid)).reusable_run(cell) is None
    # A constant rate after warm-up (Diffusion Policy's curves) does not depend on the run's length.
    scheduled["scheduler"] = {"type": "diffuser", "name": "constant_with_warmup", "num_warmup_steps": 2}
    config.write_text(json.dumps(scheduled))
    assert GridRunner(GridConfig.from_json(short_grid)).reusable_run(cell)["grid"] == "tiny"

    # Evaluation overrides (`eval.policy_overrides`) load each checkpoint as `lerobot-eval --policy.path=...
    # --policy.<key>=<value>` does: here ACT's temporal ensembling on this grid's own runs (training unchanged).
    from harness.evaluate import load_policy

    ensembled = {"n_action_steps": 1, "temporal_ensemble_coeff": 0.01}
    _, ensembled_grid = derived(
        "tiny_ensembled", train_runs_from=["tiny"], eval={**short["eval"], "policy_overrides": ensembled}
    )
    assert dry_run(ensembled_grid).count("(evaluates grid tiny's training run)") == 2
    bench([f"--config={ensembled_grid}", "--only", "caat_numerical"])
    scored = json.loads((tmp_path / "results" / "tiny_ensembled" / "cells" / files[1].name).read_text())
    assert (
        scored["trained_by"]["grid"] == "tiny" and scored["config"]["eval"]["policy_overrides"] == ensembled
    )
    assert [e["seed"] for e in scored["checkpoints"]["4"]["episodes"]] == list(range(100_000, 100_004))
    checkpoint = train / "000004" / "pretrained_model"
    env_cfg = GridConfig.from_json(ensembled_grid).env_config("LiftBottle-v0", evaluation=True)
    loaded = load_policy(checkpoint, env_cfg, overrides=ensembled)
    assert loaded.policy.config.n_action_steps == 1 and loaded.policy.temporal_ensembler is not None
    assert load_policy(checkpoint, env_cfg).policy.config.temporal_ensemble_coeff is None
    with pytest.raises(NotImplementedError, match="`n_action_steps` must be 1"):  # the config's own check
        load_policy(checkpoint, env_cfg, overrides={"temporal_ensemble_coeff": 0.01})

    # A longer grid of the same cells continues this grid's finished runs (`extend_runs_from`): their
    # checkpoints are copied into its own run, which resumes from the last one to its own steps.
    long, long_grid = derived("tiny_long", steps=6, extend_runs_from=["tiny"])
    assert dry_run(long_grid).count("(continues grid tiny's run from step 4)") == 2
    source = tmp_path / "work" / "train" / "tiny" / files[0].stem / "checkpoints"
    source_weights = (source / "000004" / "pretrained_model" / "model.safetensors").read_bytes()
    bench([f"--config={long_grid}", "--only", "camera_only"])
    extended = json.loads((tmp_path / "results" / "tiny_long" / "cells" / files[0].name).read_text())
    assert extended["extended_from"]["grid"] == "tiny" and extended["extended_from"]["steps"] == 4
    assert extended["extended_from"]["train_command"] == camera["train_command"]
    assert extended["train_resumed"] is True and extended["ranked_checkpoints"] == ["6"]
    assert "--steps=6" in extended["train_command"] and "trained_by" not in extended
    own = tmp_path / "work" / "train" / "tiny_long" / files[0].stem
    log = own.with_suffix(".log").read_text()
    assert f"--resume=true --steps=6 --output_dir={own}" in log and "lerobot-caat-collect --env" not in log
    assert sorted(p.name for p in (own / "checkpoints").iterdir()) == ["000002", "000004", "000006", "last"]
    assert (own / "checkpoints" / "last").resolve() == (own / "checkpoints" / "000006").resolve()
    assert (own / "checkpoints" / "000004" / "pretrained_model" / "model.safetensors").read_bytes() == (
        source_weights
    )
    trained = json.loads(
        (own / "checkpoints" / "000006" / "pretrained_model" / "train_config.json").read_text()
    )
    assert trained["steps"] == 6 and Path(trained["output_dir"]) == own
    # Trained but not yet evaluated, the dry run names the run's own step and where it came from.
    cell_json = tmp_path / "results" / "tiny_long" / "cells" / files[0].name
    aside = cell_json.with_suffix(".aside")
    cell_json.rename(aside)
    assert "(its run is at step 6, continued from grid tiny's step 4)" in dry_run(long_grid)
    aside.rename(cell_json)
    # The shorter grid's run is left as it was.
    assert sorted(p.name for p in source.iterdir()) == ["000002", "000004", "last"]
    assert (source / "last").resolve() == (source / "000004").resolve()
    # Not a run to continue: another setting, a run not shorter than the budget, an unfinished run, a
    # learning-rate schedule that depends on the run's length.
    for changes in ({"policy_overrides": {**long["policy_overrides"], "optimizer_lr": 3e-4}}, {"steps": 4}):
        _, other = derived("tiny_other", **{"extend_runs_from": ["tiny"], "steps": 6, **changes})
        assert GridRunner(GridConfig.from_json(other)).extendable_run(cell) is None, changes
    long_runner = GridRunner(GridConfig.from_json(long_grid))
    assert long_runner.extendable_run(cell)["steps"] == 4
    (source / "last").unlink()
    (source / "last").symlink_to("000002")
    assert long_runner.extendable_run(cell) is None
    (source / "last").unlink()
    (source / "last").symlink_to("000004")
    config = source / "000004" / "pretrained_model" / "train_config.json"
    unscheduled = config.read_text()
    config.write_text(
        json.dumps(
            {
                **json.loads(unscheduled),
                "scheduler": {"type": "cosine_decay_with_warmup", "num_decay_steps": 4},
            }
        )
    )
    assert long_runner.extendable_run(cell) is None
    config.write_text(unscheduled)

    # A grid that changes one setting is paired against this one (`compare_to`): same cells, same seeds.
    zeroed = {**json.loads(grid.read_text())["policy_overrides"], "masked_tactile_tokens": "zero"}
    _, other_grid = derived("tiny_zero", compare_to=["tiny"], policy_overrides=zeroed)
    other_cells = tmp_path / "results" / "tiny_zero" / "cells"
    other_cells.mkdir(parents=True)
    flipped = json.loads(files[1].read_text())
    episodes = flipped["checkpoints"]["4"]["episodes"]
    for e in episodes:
        e["success"] = not e["success"]
    (other_cells / files[1].name).write_text(json.dumps(flipped))
    capsys.readouterr()
    bench([f"--config={other_grid}", "--report"])
    report = capsys.readouterr().out
    assert "Paired differences against grid `tiny`" in report
    section = report.split("Paired differences against grid `tiny`")[1]
    row = next(line for line in section.splitlines() if line.startswith("| LiftBottle-v0 | 2 | CAAT"))
    assert "| CAAT (numerical) + DTM | CAAT (numerical) + DTM |" in row  # the same method first
    # then the other grid's other methods of the same task and budget
    assert "| LiftBottle-v0 | 2 | CAAT (numerical) + DTM | Camera + state (no touch) | 5 |" in section
    base = sum(not e["success"] for e in episodes) / len(episodes)  # the original cell's success
    assert f"| {100 * (1 - 2 * base):+.1f} |" in row and row.endswith("| 4 |  |") and "| 5 |" in row
