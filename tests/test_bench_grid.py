"""Benchmark grid: intervals (exact values), grid validation errors, cell enumeration."""

from __future__ import annotations

import json
import math

import pytest

from harness.grid import METHODS, GridConfig
from harness.stats import paired_difference, pearson, wilson_interval

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def test_wilson_interval_matches_closed_form_values():
    # Reference values: the roots of (p - k/n)^2 = z^2 p (1 - p) / n, z = 1.959964 (the Wilson score bounds).
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.236593, abs=1e-6) and hi == pytest.approx(0.763407, abs=1e-6)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.277533, abs=1e-6)
    lo, hi = wilson_interval(10, 10)
    assert lo == pytest.approx(0.722467, abs=1e-6) and hi == pytest.approx(1.0)
    lo, hi = wilson_interval(132, 200)
    assert lo == pytest.approx(0.591885, abs=1e-6) and hi == pytest.approx(0.722085, abs=1e-6)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes=11, n=10"):
        wilson_interval(11, 10)


def test_paired_difference_is_the_mean_difference_with_a_normal_interval():
    a = [1, 1, 0, 1, 0, 1]
    b = [0, 1, 0, 0, 0, 1]
    mean, lo, hi = paired_difference(a, b)
    d = [1, 0, 0, 1, 0, 0]
    sd = math.sqrt(sum((x - 1 / 3) ** 2 for x in d) / 5)
    assert mean == pytest.approx(1 / 3)
    assert hi - mean == pytest.approx(1.959964 * sd / math.sqrt(6), abs=1e-6)
    assert mean - lo == pytest.approx(hi - mean)
    # identical outcomes: no difference, whatever the episodes' difficulty
    assert paired_difference([1, 0, 1], [1, 0, 1]) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="pair up"):
        paired_difference([1, 0], [1])


def test_pearson():
    assert pearson([1, 2, 3, 4], [2, 4, 6, 8]) == pytest.approx(1.0)
    assert pearson([1, 2, 3, 4], [8, 6, 4, 2]) == pytest.approx(-1.0)
    assert pearson([1, 1, 1], [1, 2, 3]) is None
    assert pearson([1, 2], [1, 2]) is None


def _grid(tmp_path, **changes) -> str:
    raw = {
        "name": "t",
        "policy_config": str(ROOT / "configs/caat_act_bench_cpu.json"),
        "tasks": ["LiftBottle-v0"],
        "methods": ["camera_only", "caat_numerical_dtm"],
        "demos": [10, 5],
        "train_seeds": [1, 2],
        "steps": 20,
        "save_freq": 10,
        "collect": {"num_episodes": 10, "seed": 0},
    }
    raw.update(changes)
    path = tmp_path / "grid.json"
    path.write_text(json.dumps(raw))
    return str(path)


def test_grid_cells_cover_tasks_methods_budgets_seeds(tmp_path):
    grid = GridConfig.from_json(_grid(tmp_path))
    cells = grid.cells()
    assert len(cells) == 1 * 2 * 2 * 2
    assert len({c.cell_id for c in cells}) == len(cells)
    assert cells[0].demos == 10  # largest budget first
    assert grid.checkpoint_steps("LiftBottle-v0") == [10, 20]
    assert [c.uses_tactile for c in cells[:2]] == [False, True]
    lift = grid.signature_hash("LiftBottle-v0")
    assert lift == GridConfig.from_json(_grid(tmp_path)).signature_hash("LiftBottle-v0")
    assert lift != GridConfig.from_json(_grid(tmp_path, steps=30)).signature_hash("LiftBottle-v0")


def test_task_steps_give_one_task_its_own_budget_and_leave_the_others_settings_unchanged(tmp_path):
    plain = GridConfig.from_json(_grid(tmp_path))
    both = {"tasks": ["LiftBottle-v0", "InsertTube-v0"], "policy_overrides": {"reference_mode": "image"}}
    grid = GridConfig.from_json(_grid(tmp_path, **both, task_steps={"InsertTube-v0": 40}))
    assert grid.checkpoint_steps("InsertTube-v0") == [10, 20, 30, 40]
    assert grid.checkpoint_steps("LiftBottle-v0") == [10, 20]
    assert grid.training_signature("InsertTube-v0")["steps"] == 40
    # Finished cells of the other tasks keep their signature (the key is not part of it).
    same = GridConfig.from_json(_grid(tmp_path, **both))
    assert grid.signature_hash("LiftBottle-v0") == same.signature_hash("LiftBottle-v0")
    assert grid.signature_hash("InsertTube-v0") != same.signature_hash("InsertTube-v0")
    assert grid.signatures() == {
        "LiftBottle-v0": same.signature_hash("LiftBottle-v0"),
        "InsertTube-v0": grid.signature_hash("InsertTube-v0"),
    }
    assert plain.signatures() == {"LiftBottle-v0": plain.signature_hash("LiftBottle-v0")}


def test_the_main_grids_finished_cells_have_the_signature_it_computes_for_their_task(monkeypatch):
    """Adding a key to the grid must not orphan the cells already run (the report would mark them MIXED)."""
    monkeypatch.chdir(ROOT)
    grid = GridConfig.from_json(ROOT / "benchmarks/grids/cpu_main.json")
    cells = sorted((ROOT / "benchmarks/results/cpu_main/cells").glob("*.json"))
    assert cells
    for path in cells:
        data = json.loads(path.read_text())
        assert data["signature"] == grid.signature_hash(data["cell"]["task"]), path.name


def test_every_paper_method_is_defined():
    assert set(METHODS) == {
        "camera_only",
        "concat_dtm",
        "gate_dtm",
        "caat_numerical_dtm",
        "caat_binary_dtm",
        "caat_learnable_dtm",
        "concat",
        "gate",
        "caat_numerical",
    }


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"colour": 1}, r"unknown grid key\(s\) \['colour'\]"),
        ({"tasks": ["Juggle-v0"]}, "unknown task 'Juggle-v0'"),
        ({"methods": ["caat_magic"]}, "unknown method 'caat_magic'"),
        ({"demos": [11]}, r"grid.demos=\[11\].*collect.num_episodes=10"),
        ({"train_seeds": []}, "train_seeds"),
        ({"save_freq": 7}, "save_freq=7 must divide grid.steps=20"),
        ({"task_steps": {"InsertTube-v0": 40}}, r"task_steps: 'InsertTube-v0' is not one of grid.tasks"),
        (
            {"task_steps": {"LiftBottle-v0": 25}},
            r"save_freq=10 must divide grid.task_steps\['LiftBottle-v0'\]=25",
        ),
        (
            {"task_steps": {"LiftBottle-v0": 0}},
            r"task_steps\['LiftBottle-v0'\]=0: expected a positive number",
        ),
        ({"train_runs_from": ["t"]}, r"train_runs_from names this grid itself \('t'\)"),
        ({"extend_runs_from": ["t"]}, r"extend_runs_from names this grid itself \('t'\)"),
        ({"rank_checkpoints": 3}, r"rank_checkpoints=3: expected 1..2"),
        ({"eval": {"seed_start": 5}}, "eval seeds overlap the demo collection's env seeds"),
        ({"eval": {"ablations": ["blurred"]}}, "unknown ablation 'blurred'"),
        ({"eval": {"n_episodes": 10, "ablation_episodes": 20}}, "ablation_episodes"),
        (
            {"eval": {"policy_overrides": {"n_action_step": 1}}},
            r"grid.eval.policy_overrides: \['n_action_step'\] are not fields of the 'caat_act' policy config",
        ),
        ({"env": {"tactile_size": 8}}, r"grid.env: unknown caat_tactile option\(s\) \['tactile_size'\]"),
        ({"policy_overrides": {"fusion": "concat"}}, r"policy_overrides sets \['fusion'\]"),
        ({"compare_to": ["t"]}, r"compare_to names this grid itself \('t'\)"),
        ({"tasks": ["InsertTube-v0"]}, r"\['InsertTube-v0'\] start in contact.*reference_mode"),
    ],
)
def test_bad_grids_are_refused_naming_the_key(tmp_path, changes, message):
    with pytest.raises(ValueError, match=message):
        GridConfig.from_json(_grid(tmp_path, **changes))


@pytest.mark.parametrize("grid", sorted(p.name for p in (ROOT / "benchmarks" / "grids").glob("*.json")))
def test_committed_grids_are_valid_and_named_after_their_file(grid, monkeypatch):
    monkeypatch.chdir(ROOT)  # grids name their preset relative to the repository root
    cfg = GridConfig.from_json(ROOT / "benchmarks" / "grids" / grid)
    assert cfg.name == grid.removesuffix(".json")
    assert cfg.cells()


def test_evaluation_overrides_change_the_signature_only_when_set(tmp_path):
    plain = GridConfig.from_json(_grid(tmp_path))
    assert "policy_overrides" not in plain.training_signature("LiftBottle-v0")["eval"]  # earlier cells' form
    ensembled = GridConfig.from_json(
        _grid(tmp_path, eval={"policy_overrides": {"n_action_steps": 1, "temporal_ensemble_coeff": 0.01}})
    )
    assert ensembled.training_signature("LiftBottle-v0")["eval"]["policy_overrides"] == {
        "n_action_steps": 1,
        "temporal_ensemble_coeff": 0.01,
    }
    assert ensembled.signature_hash("LiftBottle-v0") != plain.signature_hash("LiftBottle-v0")


def test_image_references_are_each_tasks_collected_no_contact_images(tmp_path):
    from harness.run import GridRunner

    grid = GridConfig.from_json(
        _grid(tmp_path, tasks=["InsertTube-v0"], policy_overrides={"reference_mode": "image"})
    )
    cell = next(c for c in grid.cells() if c.uses_tactile)
    command = GridRunner(grid).train_command(cell)
    folder = GridRunner(grid).dataset_root("InsertTube-v0") / "meta" / "tactile_reference"
    images = [str(folder / "tactile_left.png"), str(folder / "tactile_right.png")]
    assert f"--policy.reference_images={json.dumps(images, separators=(',', ':'))}" in command
    assert "--policy.reference_mode=image" in command
    # Starting out of contact, the first frame is a fine reference: no choice needed.
    GridConfig.from_json(_grid(tmp_path, tasks=["InsertTube-v0"], env={"contact_at_start": False}))


def test_a_taxel_form_grid_has_its_own_dataset_and_npy_references(tmp_path):
    from harness.run import GridRunner

    keys = ["observation.tactile.tactile_left", "observation.tactile.wrench_right"]
    overrides = {"reference_mode": "image", "tactile_keys": keys, "tactile_value_range": [0, 1.5]}
    grid = GridConfig.from_json(_grid(tmp_path, env={"tactile_format": "taxels"}, policy_overrides=overrides))
    runner = GridRunner(grid)
    assert runner.dataset_root("LiftBottle-v0").name == "LiftBottle-v0_taxels_10ep_seed0"
    assert runner.dataset_repo_id("LiftBottle-v0") == "local/liftbottle-v0_taxels_10ep_seed0"
    rgb = GridRunner(GridConfig.from_json(_grid(tmp_path)))
    assert rgb.dataset_root("LiftBottle-v0").name == "LiftBottle-v0_10ep_seed0"  # unchanged for the RGB form
    command = runner.train_command(next(c for c in grid.cells() if c.uses_tactile))
    folder = runner.dataset_root("LiftBottle-v0") / "meta" / "tactile_reference"
    refs = [str(folder / "tactile_left.npy"), str(folder / "wrench_right.npy")]
    assert f"--policy.reference_images={json.dumps(refs, separators=(',', ':'))}" in command


def test_each_collected_setting_has_its_own_dataset_folder(tmp_path):
    from harness.run import GridRunner, collection_form

    assert collection_form({}) == ""
    assert collection_form({"observation_height": 96, "render_tactile": False}) == ""  # defaults, render only
    assert collection_form({"observation_height": 48, "observation_width": 48}) == "_cam48x48"
    assert collection_form({"observation_width": 64}) == "_cam96x64"
    assert (
        collection_form({"tactile_noise_std": 0.0, "tactile_format": "taxels", "tactile_height": 32})
        == "_taxels_tac32x64_tactile_noise_std-0.0"
    )
    grid = GridConfig.from_json(_grid(tmp_path, env={"observation_height": 48, "observation_width": 48}))
    assert GridRunner(grid).dataset_root("LiftBottle-v0").name == "LiftBottle-v0_cam48x48_10ep_seed0"


def test_cli_flags_are_what_draccus_reads():
    from lerobot_caat.cli_args import cli_flags

    settings = {"pretrained_backbone_weights": None, "tactile_image_size": (16, 16), "use_tactile": False}
    settings |= {"fusion": "caat", "rho": 0.8, "reference_images": ["a.png", "b.png"]}
    assert cli_flags("policy", settings) == [
        "--policy.pretrained_backbone_weights=null",
        "--policy.tactile_image_size=[16,16]",
        "--policy.use_tactile=false",
        "--policy.fusion=caat",
        "--policy.rho=0.8",
        '--policy.reference_images=["a.png","b.png"]',
    ]


def test_paired_differences_use_only_the_training_seeds_both_methods_have(tmp_path):
    """Committed cells: CAAT has seed 1000 only, concat seeds 1000 and 1001; the pair is CAAT 1000 vs concat 1000."""
    import shutil
    from pathlib import Path

    from harness.cells import CellResult
    from harness.report import write_report

    src = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "pilot_paper_cpu" / "cells"
    names = [
        f"LiftBottle-v0__{m}__100demos__seed{s}.json"
        for m, s in [("caat_numerical_dtm", 1000), ("concat_dtm", 1000), ("concat_dtm", 1001)]
    ]
    (tmp_path / "cells").mkdir()
    for name in names:
        shutil.copy(src / name, tmp_path / "cells" / name)
    caat, concat = (CellResult(json.loads((src / n).read_text())).episode_scores() for n in names[:2])
    expected = 100 * sum(caat[s] - concat[s] for s in caat) / len(caat)
    report = write_report(tmp_path)
    section = report.split("## Paired differences (same evaluation episodes")[1].split("##")[0]
    row = next(line for line in section.splitlines() if "| CAAT (numerical) + DTM | Concat + DTM |" in line)
    assert f"| 1000 | {expected:+.1f} |" in row and row.endswith("| 200 |  |")  # one seed: no per-seed column


def test_differences_pooled_over_tasks_are_the_mean_of_the_tasks_paired_differences(tmp_path):
    """Committed cpu_main cells of two tasks, 200 paired episodes each: the pooled row is the tasks' mean
    difference over the 400 (task, episode) units, with the normal interval of those units."""
    import shutil
    from pathlib import Path

    from harness.cells import CellResult, pooled_scores
    from harness.report import write_report
    from harness.stats import paired_difference

    src = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "cpu_main" / "cells"
    (tmp_path / "cells").mkdir()
    diffs_a, diffs_b = [], []
    for task in ("LiftBottle-v0", "InsertTube-v0"):
        scores = []
        for method in ("caat_numerical_dtm", "concat_dtm"):
            names = [f"{task}__{method}__100demos__seed{s}.json" for s in (1000, 1001)]
            for name in names:
                shutil.copy(src / name, tmp_path / "cells" / name)
            scores.append(pooled_scores([CellResult(json.loads((src / n).read_text())) for n in names]))
        episodes = sorted(scores[0])
        assert len(episodes) == 200 and sorted(scores[1]) == episodes
        diffs_a += [scores[0][e] for e in episodes]
        diffs_b += [scores[1][e] for e in episodes]
    mean, lo, hi = paired_difference(diffs_a, diffs_b)
    report = write_report(tmp_path)
    section = report.split("Pooled over tasks")[1].split("##")[0]
    row = next(line for line in section.splitlines() if "| CAAT (numerical) + DTM | Concat + DTM |" in line)
    assert row.startswith("| 2 tasks | 100 |")
    # 4 methods x 2 seeds: too few for a pooled run variance, so the widened column reads n/a.
    assert f"| 1000, 1001 | {100 * mean:+.1f} | [{100 * lo:+.1f}, {100 * hi:+.1f}] | n/a | 400 |" in row
    per_task = report.split("## Paired differences (same evaluation episodes")[1].split("Pooled over tasks")[
        0
    ]
    task_means = [
        float(line.split("|")[6])
        for line in per_task.splitlines()
        if "| CAAT (numerical) + DTM | Concat + DTM |" in line
    ]
    assert len(task_means) == 2 and abs(sum(task_means) / 2 - 100 * mean) < 0.1  # rounding of the rows


def test_learning_curve_table_pools_seeds_per_step_with_wilson_intervals(tmp_path):
    """Two synthetic curve cells (seeds 1 and 2, checkpoints 2 and 4, one ranked): exact pooled values."""
    from harness.cells import CellResult, curve_points
    from harness.report import learning_curve_table

    def cell(seed: int, wins: dict[str, int]) -> CellResult:
        checkpoints = {
            step: {"episodes": [{"seed": 100 + i, "success": i < k} for i in range(10)]}
            for step, k in wins.items()
        }
        cell = {"task": "LiftBottle-v0", "demos": 2, "method": "concat_dtm", "seed": seed}
        return CellResult({"cell": cell, "checkpoints": checkpoints, "ranked_checkpoints": ["4"]})

    cells = [cell(1, {"2": 3, "4": 6}), cell(2, {"2": 5, "4": 8})]
    assert curve_points(cells)[("LiftBottle-v0", 2, "concat_dtm")] == {
        2: {1: (3, 10), 2: (5, 10)},
        4: {1: (6, 10), 2: (8, 10)},
    }
    rows = [line for line in learning_curve_table(cells) if line.startswith("| LiftBottle-v0")]
    lo, hi = wilson_interval(8, 20)
    assert (
        rows[0]
        == f"| LiftBottle-v0 | 2 | Concat + DTM | 2 | 40.0 | [{100 * lo:.1f}, {100 * hi:.1f}] | 1: 30.0, 2: 50.0 |"
    )
    assert rows[1].startswith("| LiftBottle-v0 | 2 | Concat + DTM | 4 | 70.0 |") and len(rows) == 3
    # The budget row (window = the one ranked checkpoint): best at the last step, so no plateau is shown.
    assert rows[2] == (
        "| LiftBottle-v0 | 2 | 1, 2 | Concat + DTM: 2: 40.0, 4: 70.0 | 4 (the curve's last step: no plateau shown) |"
    )
    # Step 4 is within 5 points of the best (85 against 90), but the best is the last step alone: no plateau.
    rising = [cell(1, {"2": 3, "4": 9, "6": 9}), cell(2, {"2": 5, "4": 8, "6": 9})]
    assert learning_curve_table(rising)[-1] == (
        "| LiftBottle-v0 | 2 | 1, 2 | Concat + DTM: 2: 40.0, 4: 85.0, 6: 90.0 | "
        "4 (best of Concat + DTM at the curve's last step: no plateau shown) |"
    )
    level = [cell(1, {"2": 3, "4": 9, "6": 9}), cell(2, {"2": 5, "4": 9, "6": 9})]
    assert learning_curve_table(level)[-1].endswith("| Concat + DTM: 2: 40.0, 4: 90.0, 6: 90.0 | 4 |")
    # A cell evaluated only at its ranked checkpoints is not a curve.
    assert learning_curve_table([cell(3, {"4": 1})]) == []


def test_step_budget_is_the_smallest_step_within_five_points_of_every_methods_best():
    from harness.report import step_budget, window_scores

    # One seed, 100 episodes per checkpoint: concat 17, 46, 58, 60, 58, 71, 54, 61 % at steps 300..2400.
    concat = {300 * (i + 1): {1000: (k, 100)} for i, k in enumerate([17, 46, 58, 60, 58, 71, 54, 61])}
    caat = {300 * (i + 1): {1000: (k, 100)} for i, k in enumerate([32, 43, 51, 71, 73, 70, 54, 62])}
    scores = {"concat_dtm": window_scores(concat, 2), "caat_numerical_dtm": window_scores(caat, 2)}
    assert scores["concat_dtm"] == pytest.approx(
        {600: 0.315, 900: 0.52, 1200: 0.59, 1500: 0.59, 1800: 0.645, 2100: 0.625, 2400: 0.575}
    )
    assert min(scores["concat_dtm"]) == 600  # the first full window of two checkpoints
    # concat's best is 64.5 (1800): 59.0 at 1500 is 5.5 below; CAAT's best 72.0 (1500) and 71.5 at 1800.
    assert step_budget(scores) == 1800
    assert step_budget({"concat_dtm": scores["concat_dtm"]}) == 1800
    assert step_budget({"caat_numerical_dtm": scores["caat_numerical_dtm"]}) == 1500
    # Seeds pool by episodes: (30 + 50) / 200 at one step.
    assert window_scores({300: {1: (30, 100), 2: (50, 100)}}, 1) == {300: 0.4}


def test_pool_with_adds_same_setting_cells_of_another_grid_and_leaves_out_the_rest(tmp_path):
    """Own grid: pilot's concat cells; pooled: pilot's camera cells of the same settings (100 and 25 demos) and
    one camera cell with other settings (left out, counted)."""
    import shutil
    from pathlib import Path

    from harness.report import write_report

    src = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "pilot" / "cells"
    own, other = tmp_path / "own", tmp_path / "other"
    (own / "cells").mkdir(parents=True)
    (other / "cells").mkdir(parents=True)
    for seed in (1000, 1001):
        name = f"LiftBottle-v0__concat_dtm__100demos__seed{seed}.json"
        shutil.copy(src / name, own / "cells" / name)
    shutil.copy(src / "LiftBottle-v0__camera_only__100demos__seed1000.json", other / "cells")
    shutil.copy(src / "LiftBottle-v0__camera_only__25demos__seed1000.json", other / "cells")
    changed = json.loads((src / "LiftBottle-v0__camera_only__100demos__seed1001.json").read_text())
    changed["signature"] = "somethingelse"
    (other / "cells" / "LiftBottle-v0__camera_only__100demos__seed1001.json").write_text(json.dumps(changed))
    signature = json.loads((src / "LiftBottle-v0__concat_dtm__100demos__seed1000.json").read_text())[
        "signature"
    ]

    report = write_report(own, pool_with=[other], signatures={"LiftBottle-v0": signature})
    note = (
        "Including 2 cells pooled from grid `other` (same settings); 1 of its cells left out: other settings."
    )
    assert note in report
    success = report.split("## Success per method")[1].split("##")[0]
    camera = next(line for line in success.splitlines() if "| 100 | Camera + state" in line)
    assert camera.startswith("| LiftBottle-v0 | 100 | Camera + state (no touch) | 1 |") and "1000: " in camera
    assert "| LiftBottle-v0 | 25 | Camera + state (no touch) | 1 |" in success
    pairs = report.split("## Paired differences (same evaluation episodes")[1].split("##")[0]
    assert any("| Concat + DTM | Camera + state (no touch) | 1000 |" in line for line in pairs.splitlines())
    # Another task's grid takes none of them.
    assert "Camera" not in write_report(own, pool_with=[other], signatures={"InsertTube-v0": signature})
    with pytest.raises(ValueError, match="needs this grid's `signatures`"):
        write_report(own, pool_with=[other])


def test_pool_with_naming_the_grid_itself_is_refused(tmp_path):
    raw = json.loads((ROOT / "benchmarks/grids/cpu_lift_variants.json").read_text())
    raw["pool_with"] = ["cpu_lift_variants"]
    path = tmp_path / "g.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(ValueError, match=r"grid.pool_with names this grid itself \('cpu_lift_variants'\)"):
        GridConfig.from_json(path)


def test_touch_use_median_leaves_out_episodes_whose_event_never_happened():
    """InsertTube and PutBottleInShelf leave their metric at -1 when the tube never reached the rim or the
    bottle was never released; the median is over the episodes that got there, and says how many did."""
    from harness.cells import CellResult
    from harness.report import _touch_summary

    def cell(gaps):
        episodes = [{"seed": i, "success": False, "metrics": {"release_gap": g}} for i, g in enumerate(gaps)]
        return CellResult({"ranked_checkpoints": ["1"], "checkpoints": {"1": {"episodes": episodes}}})

    assert _touch_summary([cell([-1.0, 0.002, -1.0, 0.004, 0.009])]) == (
        "release gap, mm 4.00 (median of the 3 of 5 episodes that got there)"
    )
    assert _touch_summary([cell([0.001, 0.003])]) == "release gap, mm 2.00"
    assert _touch_summary([cell([-1.0, -1.0])]) == "release gap, mm: never measured (0 of 2 episodes)"


def test_a_cells_commit_is_dirty_for_code_changes_but_not_for_the_harnesss_own_results(tmp_path):
    import subprocess

    from harness.run import _git_commit

    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "code.py").write_text("x = 1\n")
    (tmp_path / "benchmarks" / "results").mkdir(parents=True)
    (tmp_path / "benchmarks" / "results" / "results.md").write_text("old\n")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    (tmp_path / "benchmarks" / "results" / "results.md").write_text("regenerated\n")
    commit = _git_commit(tmp_path / "benchmarks")
    assert len(commit) == 40 and not commit.endswith("-dirty")
    (tmp_path / "code.py").write_text("x = 2\n")
    assert _git_commit(tmp_path / "benchmarks") == commit + "-dirty"


def test_outcome_table_counts_each_way_an_episode_ended_per_method():
    from harness.cells import CellResult
    from harness.report import outcome_table

    def cell(method, ends):
        episodes = [
            {
                "seed": i,
                "success": end == "success",
                "failure": None if end in ("success", "timeout") else end,
            }
            for i, end in enumerate(ends)
        ]
        data = {"cell": {"task": "LiftBottle-v0", "demos": 100, "method": method, "seed": 1}}
        return CellResult({**data, "ranked_checkpoints": ["1"], "checkpoints": {"1": {"episodes": episodes}}})

    groups = {
        ("LiftBottle-v0", 100, "concat_dtm"): [
            cell("concat_dtm", ["success", "crushed", "timeout", "success"])
        ],
        ("LiftBottle-v0", 100, "camera_only"): [cell("camera_only", ["crushed", "dropped"])],
    }
    lines = outcome_table(groups)
    assert "| LiftBottle-v0: demos | method | episodes | success | crushed | dropped | timeout |" in lines
    camera = lines.index("| 100 | Camera + state (no touch) | 2 | 0.0 | 50.0 | 50.0 | 0.0 |")
    assert lines[camera + 1] == "| 100 | Concat + DTM | 4 | 50.0 | 25.0 | 0.0 | 25.0 |"


def test_paired_differences_per_training_seed_are_each_seeds_own_paired_difference(tmp_path):
    """Committed cpu_main LiftBottle cells of CAAT and concat, seeds 1000 and 1001: the per-seed column holds
    each seed's paired difference alone, and (same 200 episodes per seed) their mean is the pooled row."""
    import shutil
    from pathlib import Path

    from harness.cells import CellResult
    from harness.report import write_report

    src = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "cpu_main" / "cells"
    (tmp_path / "cells").mkdir()
    per_seed = {}
    for seed in (1000, 1001):
        scores = []
        for method in ("caat_numerical_dtm", "concat_dtm"):
            name = f"LiftBottle-v0__{method}__100demos__seed{seed}.json"
            shutil.copy(src / name, tmp_path / "cells" / name)
            scores.append(CellResult(json.loads((src / name).read_text())).episode_scores())
        assert sorted(scores[0]) == sorted(scores[1]) and len(scores[0]) == 200
        per_seed[seed] = 100 * sum(scores[0][e] - scores[1][e] for e in scores[0]) / 200
    report = write_report(tmp_path)
    section = report.split("## Paired differences (same evaluation episodes")[1].split("##")[0]
    row = next(line for line in section.splitlines() if "| CAAT (numerical) + DTM | Concat + DTM |" in line)
    assert row.endswith(f"| 200 | 1000: {per_seed[1000]:+.1f}, 1001: {per_seed[1001]:+.1f} |")
    pooled = float(row.split("|")[6])
    assert abs(pooled - (per_seed[1000] + per_seed[1001]) / 2) < 0.051


def test_cells_table_shows_acts_l1_loss_and_the_total_loss_of_backbones_without_one(tmp_path):
    """Committed cells: an ACT cell's row carries its l1_loss (not the total, which adds the KL term), a
    Diffusion Policy cell's row its total loss (Diffusion Policy logs no l1_loss)."""
    import shutil
    from pathlib import Path

    from harness.report import write_report

    results = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
    act = results / "cpu_main" / "cells" / "LiftBottle-v0__camera_only__100demos__seed1000.json"
    diffusion = (
        results / "cpu_lift_diffusion" / "cells" / "LiftBottle-v0__camera_only__100demos__seed1000.json"
    )
    rows = {}
    for name, src in (("act", act), ("diffusion", diffusion)):
        (tmp_path / name / "cells").mkdir(parents=True)
        shutil.copy(src, tmp_path / name / "cells" / src.name)
        cells = write_report(tmp_path / name).split("## Cells")[1].split("##")[0]
        rows[name] = next(line for line in cells.splitlines() if line.startswith(f"| {src.stem} |"))
        last = json.loads(src.read_text())["train_log_tail"][-1].split()
        rows[name + "_log"] = {f.split(":")[0]: f for f in last}
    assert rows["act"].endswith(f"| {rows['act_log']['l1_loss']} |") and " loss:" not in rows["act"]
    assert rows["diffusion"].endswith(f"| {rows['diffusion_log']['loss']} |")


def test_dtm_plot_pairs_each_fusion_with_and_without_masking(tmp_path):
    """Committed LiftBottle cells of concat with and without DTM (both seeds): the DTM figure is drawn (one
    group, two bars), and a grid with only one side of the pair draws none."""
    import shutil
    from pathlib import Path

    from harness.report import write_report

    results = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
    sources = {
        "concat_dtm": results / "cpu_main" / "cells",
        "concat": results / "cpu_lift_variants" / "cells",
    }
    for name, methods in (("pair", ("concat_dtm", "concat")), ("one_side", ("concat_dtm",))):
        (tmp_path / name / "cells").mkdir(parents=True)
        for method in methods:
            for seed in (1000, 1001):
                cell = f"LiftBottle-v0__{method}__100demos__seed{seed}.json"
                shutil.copy(sources[method] / cell, tmp_path / name / "cells" / cell)
        write_report(tmp_path / name, figures=tmp_path / "figures" / name)
    assert (tmp_path / "figures" / "pair" / "dtm_ablation.png").stat().st_size > 1000
    assert (tmp_path / "figures" / "one_side" / "success_by_task.png").exists()
    assert not (tmp_path / "figures" / "one_side" / "dtm_ablation.png").exists()


def test_seed_difference_plot_needs_three_shared_seeds(tmp_path):
    """The per-seed difference figure is drawn for a pair of methods with 3 shared training seeds (committed
    cells of cpu_lift_ema_seeds15) and left out with 2, where the report's per-seed column says as much."""
    import shutil
    from pathlib import Path

    from harness.report import write_report

    cells = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "cpu_lift_ema_seeds15" / "cells"
    for name, seeds in (("three", (1007, 1008, 1009)), ("two", (1007, 1008))):
        (tmp_path / name / "cells").mkdir(parents=True)
        for method in ("concat_dtm", "caat_numerical_dtm"):
            for seed in seeds:
                cell = f"LiftBottle-v0__{method}__100demos__seed{seed}.json"
                shutil.copy(cells / cell, tmp_path / name / "cells" / cell)
        write_report(tmp_path / name, figures=tmp_path / "figures" / name)
    assert (tmp_path / "figures" / "three" / "seed_differences.png").stat().st_size > 1000
    assert (tmp_path / "figures" / "two" / "success_by_task.png").exists()
    assert not (tmp_path / "figures" / "two" / "seed_differences.png").exists()


def _synthetic_cell(task, method, seed, checkpoint_successes, n=100):
    """A cell whose ranked checkpoints succeed on the first k of n episodes each."""
    from harness.cells import CellResult

    checkpoints = {
        str(300 * (i + 1)): {"episodes": [{"seed": e, "success": e < k} for e in range(n)]}
        for i, k in enumerate(checkpoint_successes)
    }
    return CellResult(
        {
            "cell": {"task": task, "demos": 100, "method": method, "seed": seed},
            "checkpoints": checkpoints,
            "ranked_checkpoints": list(checkpoints),
        }
    )


def test_variance_components_subtract_the_episode_noise_they_can_see():
    """Nested successes (checkpoint 2 succeeds on every episode checkpoint 1 does, plus m more): d = m/n and the
    episode variance of d is exactly var(m ones among n) / n; the seed term follows the same algebra."""
    import statistics

    from harness.variance import components, seed_aware_difference

    n = 100
    cells = {
        ("T", 100, "concat_dtm"): {
            1000: _synthetic_cell("T", "concat_dtm", 1000, [40, 50]),
            1001: _synthetic_cell("T", "concat_dtm", 1001, [60, 60]),
        },
        ("T", 100, "camera_only"): {
            1000: _synthetic_cell("T", "camera_only", 1000, [30, 30]),
            1001: _synthetic_cell("T", "camera_only", 1001, [30, 30]),
        },
    }

    def noise(m):  # variance of the mean of m ones and n - m zeros
        return statistics.variance([1.0] * m + [0.0] * (n - m)) / n

    ckpt_terms = [((0.1) ** 2 - noise(10)) / 2, 0.0, 0.0, 0.0]
    var_ckpt = sum(ckpt_terms) / 4
    # concat: seed means 0.45 (episodes < 40: 1, 40..49: 0.5) and 0.60; camera: equal seeds.
    a = [1.0] * 40 + [0.5] * 10 + [0.0] * 50
    b = [1.0] * 60 + [0.0] * 40
    d_noise = statistics.variance([y - x for x, y in zip(a, b, strict=True)]) / n
    seed_terms = [((0.15) ** 2 - d_noise - var_ckpt) / 2, (0.0 - 0.0 - var_ckpt) / 2]
    comp = components(cells)
    assert comp["df_ckpt"] == 4 and comp["df_seed"] == 2
    assert abs(comp["var_ckpt"] - var_ckpt) < 1e-12
    assert abs(comp["raw_var_seed"] - sum(seed_terms) / 2) < 1e-12
    assert comp["var_seed"] == max(0.0, sum(seed_terms) / 2)

    mean, report, wider, seeds, extra = seed_aware_difference(
        cells, "T", 100, "concat_dtm", "camera_only", comp
    )
    assert seeds == [1000, 1001] and abs(mean - (0.525 - 0.30)) < 1e-12
    assert wider[0] < report[0] < mean < report[1] < wider[1]


def test_variance_seed_term_of_more_than_two_seeds_is_their_sample_variance_less_the_noise():
    """Three seeds of a method give the mean over their three pairs, with 2 degrees of freedom (for noiseless
    means that mean is exactly the sample variance of the seed means); pooled with a 2-seed method by degrees
    of freedom; a seed evaluated on other episodes is left out of its method's sample."""
    import statistics

    from harness.variance import components

    n = 100

    def noise(m):  # variance of the mean of m ones and n - m zeros (nested successes)
        return statistics.variance([1.0] * m + [0.0] * (n - m)) / n

    three = {
        s: _synthetic_cell("T", "concat_dtm", s, [k, k]) for s, k in ((1000, 40), (1001, 50), (1002, 70))
    }
    three[1003] = _synthetic_cell("T", "concat_dtm", 1003, [10, 10], n=80)  # other episodes: left out
    cells = {
        ("T", 100, "concat_dtm"): three,
        ("T", 100, "camera_only"): {
            s: _synthetic_cell("T", "camera_only", s, [30, 30]) for s in (1000, 1001)
        },
    }
    pairs = [(0.1, 10), (0.3, 30), (0.2, 20)]
    term3 = statistics.mean([(d * d - noise(m)) / 2 for d, m in pairs])
    assert abs(statistics.mean([d * d / 2 for d, _ in pairs]) - statistics.variance([0.4, 0.5, 0.7])) < 1e-12
    comp = components(cells)
    assert comp["var_ckpt"] == 0.0
    assert comp["df_seed"] == 3 and comp["seed_groups"] == 2
    assert abs(comp["raw_var_seed"] - (2 * term3 + 1 * 0.0) / 3) < 1e-12


def test_per_seed_difference_is_the_t_interval_over_the_seeds_differences(capsys):
    """Three seeds whose differences are 0.1, 0.2 and 0.3 (nested successes, both checkpoints averaged): mean
    0.2, SD 0.1, t quantile 4.30 at 2 degrees of freedom; the CLI prints that row, and one shared seed raises."""
    from pathlib import Path

    from harness.variance import main, per_seed_difference, seed_differences

    cells = {
        ("T", 100, "caat_numerical_dtm"): {
            s: _synthetic_cell("T", "caat_numerical_dtm", s, [k, k + 2])
            for s, k in ((1000, 50), (1001, 60), (1002, 70))
        },
        ("T", 100, "concat_dtm"): {
            s: _synthetic_cell("T", "concat_dtm", s, [k - 2, k + 4])
            for s, k in ((1000, 40), (1001, 40), (1002, 40))
        },
    }
    mean, (lo, hi), seeds = per_seed_difference(cells, "T", 100, "caat_numerical_dtm", "concat_dtm")
    half = 4.30 * 0.1 / math.sqrt(3)
    assert seeds == [1000, 1001, 1002]
    by_seed = seed_differences(cells, "T", 100, "caat_numerical_dtm", "concat_dtm")
    assert list(by_seed) == seeds and all(
        abs(by_seed[s] - d) < 1e-12 for s, d in ((1000, 0.1), (1001, 0.2), (1002, 0.3))
    )
    assert abs(mean - 0.2) < 1e-12 and abs(lo - (0.2 - half)) < 1e-12 and abs(hi - (0.2 + half)) < 1e-12
    with pytest.raises(ValueError, match="share 1 training seed"):
        per_seed_difference(
            {**cells, ("T", 100, "gate_dtm"): {1000: _synthetic_cell("T", "gate_dtm", 1000, [10, 10])}},
            "T",
            100,
            "gate_dtm",
            "concat_dtm",
        )

    results = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
    main(["--results", str(results / "cpu_lift_ema_seeds"), "--pairs", "caat_numerical_dtm:concat_dtm"])
    out = capsys.readouterr().out.splitlines()
    # The committed cells' per-seed rates (both checkpoints averaged): CAAT 67.75 / 64.25, concat 69.25 / 61.25
    # at seeds 1002 / 1003, so differences -1.5 and +3.0: mean +0.75, SD 3.18, t(1 df) 12.706 -> [-27.8, +29.3].
    assert (
        "| LiftBottle-v0 | 100 | CAAT (numerical) + DTM minus Concat + DTM | 2 | +0.8 | [-27.8, +29.3] |"
        in out
    )


def test_variance_groups_keep_pooled_copies_once_and_other_settings_apart():
    from harness.variance import by_seed

    def cell(grid, signature, seed=1000):
        c = _synthetic_cell("T", "gate_dtm", seed, [40, 50])
        c.data.update(grid=grid, signature=signature)
        return c

    main, copy, own_rate = cell("main", "s1"), cell("variants", "s1"), cell("scalar_lr", "s2")
    groups = by_seed([main, copy, own_rate, cell("scalar_lr", "s2", seed=1001)])
    assert set(groups) == {("T", 100, "gate_dtm"), ("T", 100, "gate_dtm@scalar_lr")}
    assert groups["T", 100, "gate_dtm"] == {1000: main}
    assert sorted(groups["T", 100, "gate_dtm@scalar_lr"]) == [1000, 1001]


def test_variance_cli_reproduces_the_reports_intervals_and_widens_them(capsys):
    """On the committed cpu_main cells the episode-only interval of the three-task mean is the report's pooled
    row (-0.9 [-3.1, +1.4], docs/results.md), and the seed-and-checkpoint interval contains it."""
    from pathlib import Path

    from harness.variance import main

    results = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "cpu_main"
    main(["--results", str(results), "--pairs", "caat_numerical_dtm:concat_dtm"])
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| mean of 3 tasks"))
    cells = [c.strip() for c in row.split("|")]
    assert cells[4:6] == ["-0.9", "[-3.1, +1.4]"]
    lo, hi = (float(x) for x in cells[6].strip("[]").split(","))
    assert lo < -3.1 and hi > 1.4
    with pytest.raises(SystemExit, match="unknown method 'nope'"):
        main(["--results", str(results), "--pairs", "nope:concat_dtm"])


def test_seeds_needed_is_the_normal_power_formula_rounded_up():
    """S = (z_0.975 + z_power)^2 V / d^2: a variance that makes it exactly 7 gives 7, a hair more gives 8;
    halving the difference quadruples the seeds; bad arguments name themselves."""
    from statistics import NormalDist

    from harness.variance import seeds_needed

    z = NormalDist().inv_cdf(0.975) + NormalDist().inv_cdf(0.8)
    exact = 0.1**2 * 7 / z**2
    assert seeds_needed(0.1, exact) == 7
    assert seeds_needed(0.1, exact * 1.001) == 8
    assert seeds_needed(0.05, exact) == 28
    assert seeds_needed(0.1, 1e-9) == 1
    z90 = NormalDist().inv_cdf(0.975) + NormalDist().inv_cdf(0.9)
    assert seeds_needed(0.1, 0.1**2 * 3 / z90**2, power=0.9) == 3
    with pytest.raises(ValueError, match="difference must be > 0"):
        seeds_needed(0.0, exact)
    with pytest.raises(ValueError, match=r"power must be in \[0.5, 1\)"):
        seeds_needed(0.1, exact, power=1.0)


def test_variance_cli_sizes_a_ranking_from_the_measured_terms(capsys):
    """On the committed EMA cells (4 seeds of concat and CAAT on LiftBottle) the sizing column is the
    formula on that row's own per-seed variance (episode term x seeds + run term x seeds): 18 / 5 seeds per
    method for 5 / 10 points, the numbers docs/results.md quotes."""
    from pathlib import Path

    from harness.variance import collect, components, main, seed_aware_difference, seeds_needed

    root = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
    results = [root / "cpu_lift_ema", root / "cpu_lift_ema_seeds"]
    main(["--results", *map(str, results), "--pairs", "caat_numerical_dtm:concat_dtm"])
    row = next(
        line for line in capsys.readouterr().out.splitlines() if line.startswith("| LiftBottle-v0 | 100")
    )
    groups = collect(results)
    comp = components(groups)
    _, (lo, hi), _, seeds, extra = seed_aware_difference(
        groups, "LiftBottle-v0", 100, "caat_numerical_dtm", "concat_dtm", comp
    )
    per_seed = len(seeds) * (((hi - lo) / (2 * 1.96)) ** 2 + extra)
    expected = f"{seeds_needed(0.05, per_seed)} / {seeds_needed(0.10, per_seed)}"
    assert expected == "18 / 5"
    assert row.rstrip(" |").endswith(expected)


def test_variance_checkpoint_term_from_a_step_uses_consecutive_evaluated_checkpoints():
    from harness.variance import components

    cells = {("T", 100, "concat_dtm"): {1000: _synthetic_cell("T", "concat_dtm", 1000, [40, 50, 50])}}
    every = components(cells)  # pairs (300, 600) and (600, 900)
    late = components(cells, from_step=600)  # the pair (600, 900) only: no change, no noise
    assert every["df_ckpt"] == 2 and late["df_ckpt"] == 1 and late["var_ckpt"] == 0.0
    assert every["var_ckpt"] > 0 and every["df_seed"] == 0


def test_report_widens_paired_intervals_with_the_run_variance_of_its_own_cells(tmp_path, capsys):
    """The committed cpu_main cells (12 methods with two seeds): each paired row's widened interval is the one
    `harness.variance` computes from the same cells, and it contains the episode interval."""
    import shutil
    from pathlib import Path

    from harness.report import write_report
    from harness.variance import main

    src = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "cpu_main"
    shutil.copytree(src / "cells", tmp_path / "cells")
    report = write_report(tmp_path)
    section = report.split("## Paired differences (same evaluation episodes")[1].split("Pooled over tasks")[0]
    assert "checkpoint SD" in section and "from 24 checkpoint pairs and 12 methods with two seeds" in section
    row = next(
        line
        for line in section.splitlines()
        if line.startswith("| LiftBottle-v0 | 100 | CAAT (numerical) + DTM | Concat + DTM |")
    )
    cols = [c.strip() for c in row.split("|")]
    main(["--results", str(src), "--pairs", "caat_numerical_dtm:concat_dtm"])
    cli = next(
        line for line in capsys.readouterr().out.splitlines() if line.startswith("| LiftBottle-v0 | 100 |")
    )
    cli_cols = [c.strip() for c in cli.split("|")]
    assert cols[6:9] == cli_cols[4:7]  # difference, episode interval, widened interval
    (lo, hi), (wlo, whi) = ([float(x) for x in c.strip("[]").split(",")] for c in cols[7:9])
    assert wlo < lo < hi < whi


def test_variance_skips_runs_evaluated_on_other_episodes():
    """A seed evaluated on fewer episodes than its sibling is no paired seed difference: left out, and a report
    over such cells still renders (n/a where too few pairs remain)."""
    from harness.variance import components

    cells = {
        ("T", 100, "concat_dtm"): {
            1000: _synthetic_cell("T", "concat_dtm", 1000, [40, 50]),
            1001: _synthetic_cell("T", "concat_dtm", 1001, [30, 30], n=80),
        }
    }
    comp = components(cells)
    assert comp["df_seed"] == 0 and comp["df_ckpt"] == 2


def test_plotted_points_with_fewer_seeds_than_the_rest_say_how_many():
    from harness.plots import seed_notes

    assert seed_notes([2, 2, 2]) == [None, None, None]
    assert seed_notes([2, 1, 2]) == [None, "1 seed", None]
    assert seed_notes([4, 2, 1]) == [None, "2 seeds", "1 seed"]
    assert seed_notes([]) == []


def test_report_names_each_machine_and_warns_when_cells_come_from_several(tmp_path):
    """Old cells (no CPU model recorded) show the platform's processor field; a cell from another CPU is named
    by its model and the report says to compare within a machine."""
    import json
    import shutil
    from pathlib import Path

    from harness.report import write_report

    src = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "cpu_lift_ema" / "cells"
    shutil.copytree(src, tmp_path / "cells")
    one = write_report(tmp_path)
    assert "machine x86_64 x2." in one and "more than one machine" not in one
    assert "n/a: fewer than 5 degrees of freedom for the seed term" in one  # 2 methods x 2 seeds: 2
    path = sorted((tmp_path / "cells").glob("*.json"))[0]
    cell = json.loads(path.read_text())
    cell["machine"]["cpu_model"] = "AMD EPYC"
    path.write_text(json.dumps(cell))
    two = write_report(tmp_path)
    assert "machine AMD EPYC x2, x86_64 x2." in two and "Cells from more than one machine" in two
    # One model name, two generations (a hypervisor's bare "AMD EPYC"): still two machines.
    cell["machine"]["cpu_generation"] = "family 26 model 2"
    path.write_text(json.dumps(cell))
    for other in sorted((tmp_path / "cells").glob("*.json"))[1:]:
        data = json.loads(other.read_text())
        data["machine"]["cpu_model"] = "AMD EPYC"
        other.write_text(json.dumps(data))
    three = write_report(tmp_path)
    assert "machine AMD EPYC (family 26 model 2) x2, AMD EPYC x2." in three
    assert "Cells from more than one machine" in three


def test_cpu_generation_reads_family_and_model_from_cpuinfo():
    """The "model" line, not "model name", and None where the fields are missing (not Linux, some ARM)."""
    from harness.run import cpu_generation

    cpuinfo = (
        "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\n"
    )
    assert cpu_generation(cpuinfo) == "family 26 model 2"
    assert cpu_generation("processor\t: 0\nmodel name\t: AMD EPYC\n") is None
    assert cpu_generation("") is None


def test_cpu_label_names_the_generation_where_cpuinfo_has_it():
    from harness.run import cpu_label

    cpuinfo = "cpu family\t: 25\nmodel\t\t: 1\nmodel name\t: AMD EPYC\n"
    assert cpu_label(cpuinfo) == "AMD EPYC (family 25 model 1)"
    assert cpu_label("model name\t: Intel Xeon\n") == "Intel Xeon"


def test_length_free_schedules_give_the_same_rates_however_long_the_run():
    """`train_runs_from` reuses a longer run's checkpoint only under a schedule whose rates do not depend on
    the run's length: checked against LeRobot's own scheduler build, and a cosine schedule is refused."""
    import torch
    from lerobot.optim.schedulers import DiffuserSchedulerConfig

    from harness.run import LENGTH_FREE_DIFFUSER_SCHEDULES, schedule_is_length_free

    def rates(name: str, run_length: int) -> list[float]:
        optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1e-4)
        scheduler = DiffuserSchedulerConfig(name=name, num_warmup_steps=5).build(optimizer, run_length)
        out = []
        for _ in range(20):
            optimizer.step()
            scheduler.step()
            out.append(scheduler.get_last_lr()[0])
        return out

    for name in LENGTH_FREE_DIFFUSER_SCHEDULES:
        assert rates(name, 20) == rates(name, 2000), name
        assert schedule_is_length_free({"type": "diffuser", "name": name, "num_warmup_steps": 500})
    assert rates("cosine", 20) != rates("cosine", 2000)
    assert schedule_is_length_free(None)
    assert not schedule_is_length_free({"type": "diffuser", "name": "cosine", "num_warmup_steps": 500})
    assert not schedule_is_length_free({"type": "cosine_decay_with_warmup", "num_decay_steps": 4})


def test_a_cell_a_pool_with_grid_finished_with_the_same_settings_is_done_and_not_trained_again(
    tmp_path, monkeypatch, capsys
):
    """Pooled grid `earlier` holds concat seed 1000 (same settings) and CAAT seed 1000 with other settings:
    the first is done here (dry run says where; run_cell returns its JSON and trains nothing), the second and
    every cell no grid holds are to run."""
    import shutil

    from harness.grid import Cell
    from harness.run import GridRunner, main

    monkeypatch.chdir(ROOT)
    raw = json.loads((ROOT / "benchmarks/grids/cpu_lift_ema_seeds15.json").read_text())
    raw.update(
        name="later",
        methods=["concat_dtm", "caat_numerical_dtm"],
        train_seeds=[1000, 1001],
        pool_with=["earlier"],
        results_dir=str(tmp_path / "results"),
        work_dir=str(tmp_path / "work"),
        figures_dir=str(tmp_path / "figures"),
    )
    grid_path = tmp_path / "later.json"
    grid_path.write_text(json.dumps(raw))
    src = ROOT / "benchmarks/results/cpu_lift_ema/cells"
    earlier = tmp_path / "results" / "earlier" / "cells"
    earlier.mkdir(parents=True)
    concat = "LiftBottle-v0__concat_dtm__100demos__seed1000"
    caat = "LiftBottle-v0__caat_numerical_dtm__100demos__seed1000"
    shutil.copy(src / f"{concat}.json", earlier)
    changed = json.loads((src / f"{caat}.json").read_text())
    changed["signature"] = "somethingelse"
    (earlier / f"{caat}.json").write_text(json.dumps(changed))

    main([f"--config={grid_path}", "--dry_run"])
    lines = capsys.readouterr().out.splitlines()
    assert f"done  {concat}  (finished in grid earlier, pooled)" in lines
    assert f"todo  {caat}" in lines
    assert "todo  LiftBottle-v0__concat_dtm__100demos__seed1001" in lines
    assert lines[-1] == "1 of 4 cells done"

    runner = GridRunner(GridConfig.from_json(grid_path))
    assert runner.run_cell(Cell("LiftBottle-v0", "concat_dtm", 100, 1000)) == earlier / f"{concat}.json"
    assert not (tmp_path / "work").exists() and not (tmp_path / "results" / "later").exists()
    # Its report, before any cell of its own, is the pooled cell's.
    report = runner.report()
    assert "Including 1 cells pooled from grid `earlier` (same settings)" in report
    assert (tmp_path / "results" / "later" / "results.md").read_text() == report


def test_cpu_lift_ema_seeds15_counts_every_earlier_ema_seed_as_done(monkeypatch):
    """The 15-seed ranking extends the two EMA grids of seeds 1002-1006: each of their cells has its settings (else it would be
    trained again and the report would mark the grid MIXED)."""
    from harness.run import GridRunner

    monkeypatch.chdir(ROOT)
    grid = GridConfig.from_json(ROOT / "benchmarks/grids/cpu_lift_ema_seeds15.json")
    earlier = {
        p.stem
        for name in grid.pool_with
        for p in (ROOT / "benchmarks/results" / name / "cells").glob("*.json")
    }
    assert len(earlier) == 15
    runner = GridRunner(grid)
    cells = {c.cell_id: c for c in grid.cells()}
    assert earlier <= set(cells)
    assert all(runner.done_path(cells[cell_id]) is not None for cell_id in earlier)
