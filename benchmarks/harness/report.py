"""Tables and plots from a grid's cell JSONs (``python benchmarks/run_grid.py --config=... --report``).

Success of a cell is averaged over its ranked checkpoints (the last ``rank_checkpoints``) and evaluation
episodes; a method's success pools its training seeds. Intervals are 95%: Wilson on the pooled episode
outcomes (per cell and per method), and for paired differences between two methods a normal interval over
evaluation episodes, where each episode's score is the method's success on that env seed averaged over its
training seeds and ranked checkpoints (the same seeds for every method, so episode difficulty cancels).
The pooled Wilson interval treats checkpoints and seeds as independent draws; with 2 seeds the spread
between seeds is shown per cell rather than folded into one interval.
"""

from __future__ import annotations

import csv
import json
import statistics
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

from harness import variance
from harness.cells import (
    CellResult,
    curve_points,
    group_cells,
    load_cells,
    method_order,
    paired_scores,
    pooled_counts,
    pooled_success,
)
from harness.grid import METHODS
from harness.plots import write_plots
from harness.stats import paired_difference, pearson, wilson_interval

# Headline touch-use metric per task family (lower is better except the correlation).
TOUCH_METRICS = {
    "grip_force_ratio": "peak/required grip force (median)",
    "insertion_offset_error": "insertion offset error at the rim, mm (median)",
    "release_gap": "release gap, mm (median)",
}
MM_METRICS = {"insertion_offset_error", "release_gap"}
# Metrics the tasks leave at -1 when what they measure never happened (the tube never reached the rim, the
# bottle was never released): a median over them would mix the sentinel in, so they are left out and counted.
EVENT_METRICS = {"insertion_offset_error", "release_gap", "press_depth"}
# Fewest degrees of freedom of the pooled seed variance (a method with k training seeds gives k - 1, see
# ``harness.variance``) for the report's widened intervals; below it that column reads n/a.
MIN_SEED_DF = 5


def machine_label(machine: dict) -> str:
    """E.g. ``"AMD EPYC (family 26 model 2) x2"``; cells written before the CPU generation was recorded show
    the model name alone (``"AMD EPYC x2"``), and those before the model name the platform's processor field
    (``"x86_64 x2"``)."""
    cuda = f" + {machine['cuda']}" if machine.get("cuda") else ""
    generation = f" ({machine['cpu_generation']})" if machine.get("cpu_generation") else ""
    return f"{machine.get('cpu_model') or machine['processor']}{generation} x{machine['cpu_count']}{cuda}"


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _interval(lo: float, hi: float) -> str:
    return f"[{_pct(lo)}, {_pct(hi)}]"


def window_scores(steps: dict[int, dict[int, tuple[int, int]]], window: int) -> dict[int, float]:
    """Step S -> success pooled over training seeds and the ``window`` evaluated checkpoints ending at S (what a
    grid with budget S and ``rank_checkpoints=window`` would rank); only steps with a full window."""
    ordered = sorted(steps)
    scores = {}
    for i in range(window - 1, len(ordered)):
        counts = [pooled_counts(steps[s]) for s in ordered[i - window + 1 : i + 1]]
        scores[ordered[i]] = sum(k for k, _ in counts) / sum(n for _, n in counts)
    return scores


def step_budget(scores: dict[str, dict[int, float]], tolerance: float = 0.05) -> int | None:
    """The smallest step at which every method's window score is within ``tolerance`` of its own best (the
    rule of docs/results.md, "How the step budget is chosen"); None if the methods share no such step."""
    common = sorted(set.intersection(*(set(v) for v in scores.values())))
    best = {m: max(v.values()) for m, v in scores.items()}
    return next(
        (s for s in common if all(v[s] >= best[m] - tolerance - 1e-9 for m, v in scores.items())), None
    )


def learning_curve_table(cells: list[CellResult]) -> list[str]:
    """Success at every evaluated checkpoint, pooled over training seeds (Wilson), with each seed's value."""
    points = curve_points(cells)
    if not points:
        return []
    lines = [
        "",
        "## Learning curve (every evaluated checkpoint, pooled over training seeds; same evaluation episodes)",
        "",
        "| task | demos | method | step | success % | 95% Wilson | per seed % |",
        "|---|---:|---|---:|---:|---|---|",
    ]
    for (task, demos, method), steps in sorted(
        points.items(), key=lambda kv: (kv[0][0], -kv[0][1], method_order(METHODS).index(kv[0][2]))
    ):
        for step, per_seed in sorted(steps.items()):
            k, n = pooled_counts(per_seed)
            lo, hi = wilson_interval(k, n)
            seeds = ", ".join(f"{seed}: {_pct(v[0] / v[1])}" for seed, v in sorted(per_seed.items()))
            lines.append(
                f"| {task} | {demos} | {METHODS[method][0]} | {step} | {_pct(k / n)} | {_interval(lo, hi)} | "
                f"{seeds} |"
            )
    window = max(len(c.data["ranked_checkpoints"]) for c in cells)
    lines += [
        "",
        f'Step budget (docs/results.md, "How the step budget is chosen"): each method\'s success pooled over '
        f"training seeds and the {window} checkpoints ending at a step (what a grid with that budget ranks); the "
        "budget is the smallest step at which every method is within 5 points of its own best.",
        "",
        "| task | demos | seeds | window score per step % | budget |",
        "|---|---:|---|---|---:|",
    ]
    settings: dict[tuple[str, int], dict[str, dict]] = defaultdict(dict)
    for (task, demos, method), steps in points.items():
        settings[(task, demos)][method] = steps
    for (task, demos), methods in sorted(settings.items()):
        scores = {m: window_scores(steps, window) for m, steps in methods.items()}
        budget = step_budget(scores)
        last = max(max(steps) for steps in methods.values())
        text = "; ".join(
            f"{METHODS[m][0]}: " + ", ".join(f"{s}: {_pct(v)}" for s, v in sorted(scores[m].items()))
            for m in method_order(methods)
        )
        seeds = sorted({seed for steps in methods.values() for per in steps.values() for seed in per})
        # A method still at its best only at the last step has not been shown to plateau, even when an earlier
        # step is within the tolerance of it.
        rising = [
            METHODS[m][0]
            for m in method_order(methods)
            if last in scores[m] and all(v < scores[m][last] for s, v in scores[m].items() if s != last)
        ]
        if budget is None:
            verdict = "none"
        elif budget == last:
            verdict = f"{budget} (the curve's last step: no plateau shown)"
        elif rising:
            verdict = f"{budget} (best of {', '.join(rising)} at the curve's last step: no plateau shown)"
        else:
            verdict = f"{budget}"
        lines.append(f"| {task} | {demos} | {', '.join(map(str, seeds))} | {text} | {verdict} |")
    return lines


def _touch_summary(cells: list[CellResult]) -> str:
    eps = [e for c in cells for ck in c.ranked_episodes() for e in ck]
    if not eps:
        return ""
    metrics = eps[0]["metrics"]
    for name, label in TOUCH_METRICS.items():
        if name not in metrics:
            continue
        values = [e["metrics"][name] for e in eps if name in e["metrics"]]
        happened = [v for v in values if v >= 0] if name in EVENT_METRICS else values
        if not happened:
            return f"{label.split(' (')[0]}: never measured (0 of {len(values)} episodes)"
        med = statistics.median(happened) * (1000 if name in MM_METRICS else 1)
        text = f"{label.split(' (')[0]} {med:.2f}"
        if len(happened) < len(values):
            text += f" (median of the {len(happened)} of {len(values)} episodes that got there)"
        if name == "grip_force_ratio":
            r = pearson(
                [e["metrics"]["peak_grip_force"] for e in eps],
                [e["metrics"]["required_grip_force"] for e in eps],
            )
            text += f", corr(peak, required) {r:.2f}" if r is not None else ""
        return text
    return ""


def _ablation_rows(cells: list[CellResult]) -> list[tuple[str, float, float, float, float, float, int]]:
    """(ablation, normal success, ablated success, drop, lo, hi) on the same seeds and checkpoint."""
    rows = []
    names = sorted({a for c in cells for a in c.data.get("ablations", {})})
    for ab in names:
        normal_scores: dict[int, list[float]] = defaultdict(list)
        ablated_scores: dict[int, list[float]] = defaultdict(list)
        for c in cells:
            entry = c.data["ablations"].get(ab)
            if entry is None:
                continue
            normal = {
                e["seed"]: float(e["success"]) for e in c.data["checkpoints"][entry["checkpoint"]]["episodes"]
            }
            for e in entry["episodes"]:
                normal_scores[e["seed"]].append(normal[e["seed"]])
                ablated_scores[e["seed"]].append(float(e["success"]))
        seeds = sorted(ablated_scores)
        a = [statistics.mean(normal_scores[s]) for s in seeds]
        b = [statistics.mean(ablated_scores[s]) for s in seeds]
        mean, lo, hi = paired_difference(a, b)
        rows.append((ab, statistics.mean(a), statistics.mean(b), mean, lo, hi, len(seeds)))
    return rows


def outcome_table(groups: dict[tuple[str, int, str], list[CellResult]]) -> list[str]:
    """How the episodes ended, per task, budget and method (ranked checkpoints x seeds): success or the
    task's failure (crushed, dropped, jammed, pressed, ...), or ``timeout`` when the episode ran out."""
    outcomes: dict[tuple[str, int, str], Counter] = {}
    for key, cs in groups.items():
        counts = Counter()
        for c in cs:
            for episodes in c.ranked_episodes():
                counts.update("success" if e["success"] else e.get("failure") or "timeout" for e in episodes)
        outcomes[key] = counts
    lines = ["", "## How the episodes ended (% of the ranked episodes)", ""]
    for task in sorted({k[0] for k in groups}):
        keys = sorted(
            (k for k in groups if k[0] == task), key=lambda k: (-k[1], method_order(METHODS).index(k[2]))
        )
        names = ["success"] + sorted({o for k in keys for o in outcomes[k]} - {"success", "timeout"})
        names += ["timeout"] if any("timeout" in outcomes[k] for k in keys) else []
        lines += [
            f"| {task}: demos | method | episodes | " + " | ".join(names) + " |",
            "|---:|---|---:|" + "---:|" * len(names),
        ]
        for k in keys:
            total = sum(outcomes[k].values())
            cells = " | ".join(_pct(outcomes[k][name] / total) for name in names)
            lines.append(f"| {k[1]} | {METHODS[k[2]][0]} | {total} | {cells} |")
        lines.append("")
    return lines


def performance_table(results: Path, cells: list[CellResult]) -> list[str]:
    """Collection episodes/s, end-to-end training samples/s and evaluation episodes/s, from the JSONs."""
    lines = ["", "## Performance (wall clock of the grid's own runs)", ""]
    collections = sorted((results / "collections").glob("*.json"))
    if collections:
        lines += ["| collection | episodes | frames | seconds | episodes/s |", "|---|---:|---:|---:|---:|"]
        for path in collections:
            c = json.loads(path.read_text())
            lines.append(
                f"| {path.stem} | {c['episodes']} | {c['frames']} | {c['seconds']:.0f} | "
                f"{c['episodes'] / c['seconds']:.2f} |"
            )
        lines.append("")
    lines += [
        "| method | cells | train s (median) | training samples/s (lerobot-train end to end) | "
        "eval episodes/s | cell minutes (median) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    by_method: dict[str, list[CellResult]] = defaultdict(list)
    for c in cells:
        # A resumed run's train_s covers only its last part; a reused run (`train_runs_from`) has none.
        if not c.data.get("train_resumed") and not c.data.get("trained_by"):
            by_method[c.data["cell"]["method"]].append(c)
    for method in method_order(by_method):
        cs = by_method[method]
        samples = [
            c.data["config"]["steps"] * c.data["config"]["batch_size"] / c.data["timings"]["train_s"]
            for c in cs
        ]
        eval_eps = sum(
            len(r["episodes"])
            for c in cs
            for r in (*c.data["checkpoints"].values(), *c.data["ablations"].values())
        )
        eval_s = sum(
            r["seconds"] for c in cs for r in (*c.data["checkpoints"].values(), *c.data["ablations"].values())
        )
        minutes = statistics.median(sum(c.data["timings"].values()) / 60 for c in cs)
        lines.append(
            f"| {METHODS[method][0]} | {len(cs)} | "
            f"{statistics.median(c.data['timings']['train_s'] for c in cs):.0f} | "
            f"{statistics.median(samples):.1f} | {eval_eps / eval_s:.2f} | {minutes:.1f} |"
        )
    return lines


def comparison_table(groups: dict, baseline: Path) -> list[str]:
    """Paired differences of this grid's methods minus another grid's methods of the same task and budget:
    the same method first (one setting changed), then every other method of that grid (e.g. a CAAT variant
    against the main grid's concat and gate), on the training seeds both cells have."""
    other = group_cells(load_cells(baseline))
    lines = [
        "",
        f"## Paired differences against grid `{baseline.name}` (same task, budget and episodes)",
        "",
        f"| task | demos | method | minus (`{baseline.name}`) | training seeds | this grid % | `{baseline.name}` % | "
        "difference (points) | 95% interval | episodes | per training seed |",
        "|---|---:|---|---|---|---:|---:|---:|---|---:|---|",
    ]
    order = method_order(METHODS).index
    pairs = [
        (mine, theirs)
        for mine in sorted(groups, key=lambda k: (k[0], -k[1], order(k[2])))
        for theirs in sorted(
            (k for k in other if k[:2] == mine[:2]), key=lambda k: (k[2] != mine[2], order(k[2]))
        )
    ]
    rows = []
    for key, base in pairs:
        paired = paired_scores(groups[key], other[base])
        if paired is None:
            continue
        train_seeds, xa, xb = paired
        mean, lo, hi = paired_difference(xa, xb)
        task, demos, method = key
        rows.append(
            f"| {task} | {demos} | {METHODS[method][0]} | {METHODS[base[2]][0]} | "
            f"{', '.join(map(str, train_seeds))} | {_pct(statistics.mean(xa))} | "
            f"{_pct(statistics.mean(xb))} | {100 * mean:+.1f} | "
            f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | {len(xa)} | "
            f"{per_seed_differences(groups[key], other[base], train_seeds)} |"
        )
    if not rows:
        return [
            *lines,
            f"| no finished cell of `{baseline.name}` matches this grid's cells | | | | | | | | | | |",
        ]
    return lines + rows


def pooled_cells(
    own: list[CellResult], others: list[Path], signatures: dict[str, str]
) -> tuple[list[CellResult], list[str]]:
    """The finished cells of other grids' results folders that join this grid's: one of this grid's tasks (any
    budget: a data-efficiency grid gains the main grid's 100 demos) with that task's settings ``signatures``,
    a cell id this grid does not have. Returns them and one line per folder saying what was taken and what
    was left out."""
    taken, notes, ids = [], [], {c.data["cell_id"] for c in own}
    for folder in others:
        cells = load_cells(Path(folder))
        mine = [c for c in cells if c.key[0] in signatures and c.data["cell_id"] not in ids]
        same = [c for c in mine if c.data["signature"] == signatures[c.key[0]]]
        taken += same
        ids |= {c.data["cell_id"] for c in same}
        other = len(mine) - len(same)
        notes.append(
            f"{len(same)} cells pooled from grid `{Path(folder).name}` (same settings)"
            + (f"; {other} of its cells left out: other settings" if other else "")
        )
    return taken, notes


def per_seed_differences(cells_a: list[CellResult], cells_b: list[CellResult], seeds: list[int]) -> str:
    """The paired difference on each common training seed alone (points), e.g. ``"1000: +8.5, 1001: +3.0"``:
    whether a pooled difference is carried by every seed or by one. Empty for a single seed."""
    if len(seeds) < 2:
        return ""
    parts = []
    for seed in seeds:
        _, xa, xb = paired_scores(
            [c for c in cells_a if c.data["cell"]["seed"] == seed],
            [c for c in cells_b if c.data["cell"]["seed"] == seed],
        )
        parts.append(f"{seed}: {100 * paired_difference(xa, xb)[0]:+.1f}")
    return ", ".join(parts)


@dataclass
class RunNoise:
    """Checkpoint and seed variance pooled over a report's cells, for the widened interval column."""

    components: dict[str, float]
    # Ranked checkpoints per run (the fewest over the cells).
    checkpoints: int

    @classmethod
    def of(cls, cells: list[CellResult]) -> RunNoise | None:
        comp = variance.components(variance.by_seed(cells))
        if comp["df_seed"] < MIN_SEED_DF or comp["var_ckpt"] != comp["var_ckpt"]:
            return None
        return cls(comp, min(len(c.data["ranked_checkpoints"]) for c in cells))

    def widened(self, mean: float, lo: float, hi: float, seeds_per_task: list[int]) -> str:
        """The episode interval of a difference over ``len(seeds_per_task)`` tasks (their mean) with the run
        variance of each task's ``seeds`` training seeds added."""
        t = len(seeds_per_task)
        extra = (
            sum(variance.run_variance(self.components, s, self.checkpoints) for s in seeds_per_task) / t**2
        )
        wlo, whi = variance.widen(mean, lo, hi, extra, self.components)
        return f"[{100 * wlo:+.1f}, {100 * whi:+.1f}]"

    def describe(self) -> str:
        c = self.components
        return (
            f"checkpoint SD {100 * c['var_ckpt'] ** 0.5:.1f} points, seed SD {100 * c['var_seed'] ** 0.5:.1f} "
            f"points, from {c['df_ckpt']} checkpoint pairs and {c['seed_groups']} methods with two seeds"
            + ("" if c["df_seed"] == c["seed_groups"] else f" or more ({c['df_seed']} degrees of freedom)")
        )


def _widened(noise: RunNoise | None, mean: float, lo: float, hi: float, seeds_per_task: list[int]) -> str:
    return "n/a" if noise is None else noise.widened(mean, lo, hi, seeds_per_task)


def across_tasks_table(
    across_tasks: dict[tuple[int, str, str], list[tuple[str, list[int], list[float], list[float]]]],
    noise: RunNoise | None = None,
) -> list[str]:
    """Paired differences pooled over tasks: every (task, episode) pair is one unit, so with the same number
    of episodes per task the mean is the mean of the tasks' differences. Only method pairs on at least two
    tasks; the seeds column names a task whose common seeds differ from the others'."""
    rows = []
    order = method_order(METHODS).index
    for (demos, a, b), per_task in sorted(across_tasks.items(), key=lambda kv: (-kv[0][0], order(kv[0][1]))):
        if len(per_task) < 2:
            continue
        xa = [v for _, _, scores, _ in per_task for v in scores]
        xb = [v for _, _, _, scores in per_task for v in scores]
        mean, lo, hi = paired_difference(xa, xb)
        seeds = Counter(tuple(common) for _, common, _, _ in per_task).most_common(1)[0][0]
        seeds_text = ", ".join(map(str, seeds))
        odd = [
            f"{task}: {', '.join(map(str, common))}"
            for task, common, _, _ in per_task
            if tuple(common) != seeds
        ]
        if odd:
            seeds_text += f" ({'; '.join(odd)})"
        widened = _widened(noise, mean, lo, hi, [len(common) for _, common, _, _ in per_task])
        rows.append(
            f"| {len(per_task)} tasks | {demos} | {METHODS[a][0]} | {METHODS[b][0]} | {seeds_text} | {100 * mean:+.1f} | "
            f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | {widened} | {len(xa)} |"
        )
    if not rows:
        return []
    return [
        "",
        "Pooled over tasks (each task's paired episodes together; tasks: "
        + ", ".join(sorted({t for v in across_tasks.values() if len(v) > 1 for t, *_ in v}))
        + "):",
        "",
        "| tasks | demos | method | minus | training seeds | difference (points) | 95% interval | "
        "with checkpoints and seeds | episodes |",
        "|---|---:|---|---|---|---:|---|---|---:|",
        *rows,
    ]


def write_report(
    results: Path,
    figures: Path | None = None,
    compare_to: list[Path] = (),
    pool_with: list[Path] = (),
    signatures: dict[str, str] | None = None,
) -> str:
    """Write ``results.md`` and ``results.csv`` (and plots) for one grid; returns the Markdown.

    ``compare_to``: results folders of other grids to pair against (:func:`comparison_table`).
    ``pool_with``: results folders whose cells of this grid's tasks, each with its task's settings
    ``signatures`` (task -> signature), join this grid's cells (:func:`pooled_cells`).
    """
    results = Path(results)
    cells = load_cells(results)
    pool_notes: list[str] = []
    if pool_with:
        if signatures is None:
            raise ValueError(
                "write_report(pool_with=...) needs this grid's `signatures` (task -> signature)."
            )
        extra, pool_notes = pooled_cells(cells, list(pool_with), signatures)
        cells += extra
    if not cells:
        return f"no finished cells under {results / 'cells'}"
    groups = group_cells(cells)
    noise = RunNoise.of(cells)
    lines = [f"# Grid `{results.name}`", ""]
    commits = sorted({c.data["git_commit"] for c in cells})
    settings = sorted({c.data["signature"] for c in cells})
    # Cells of one task must share settings; tasks may differ (a task's own step budget, `task_steps`).
    mixed = sorted(
        t for t in {c.key[0] for c in cells} if len({c.data["signature"] for c in cells if c.key[0] == t}) > 1
    )
    machines = sorted({machine_label(c.data["machine"]) for c in cells})
    dates = sorted(c.data["finished"][:10] for c in cells)
    lines += [
        f"{len(cells)} cells, finished {dates[0]} .. {dates[-1]}; code {', '.join(commits)}; "
        f"grid settings {', '.join(settings)}"
        f"{f' (MIXED: cells of {mixed} come from different settings)' if mixed else ''}; "
        f"machine {', '.join(machines)}.",
        *(
            [
                "Cells from more than one machine: the simulator's floating point follows the CPU, so the same "
                "seeded episode can play out differently on each; compare methods within a machine (a training "
                "seed's cells) before across them."
            ]
            if len(machines) > 1
            else []
        ),
        *([f"Including {'; '.join(pool_notes)}."] if pool_notes else []),
        "",
        "## Success per method (ranked checkpoints x training seeds x evaluation episodes)",
        "",
        "| task | demos | method | seeds | success % | 95% Wilson | per seed % | touch use |",
        "|---|---:|---|---:|---:|---|---|---|",
    ]
    csv_rows = []
    for task, demos, method in sorted(groups, key=lambda k: (k[0], -k[1], method_order(METHODS).index(k[2]))):
        cs = groups[(task, demos, method)]
        k, n, lo, hi = pooled_success(cs)
        per_seed = ", ".join(
            f"{c.data['cell']['seed']}: {_pct(c.successes()[0] / c.successes()[1])}"
            for c in sorted(cs, key=lambda c: c.data["cell"]["seed"])
        )
        touch = _touch_summary(cs)
        lines.append(
            f"| {task} | {demos} | {METHODS[method][0]} | {len(cs)} | {_pct(k / n)} | "
            f"{_interval(lo, hi)} | {per_seed} | {touch} |"
        )
        csv_rows.append(
            {
                "task": task,
                "demos": demos,
                "method": method,
                "seeds": len(cs),
                "episodes": n,
                "success": k / n,
                "wilson_lo": lo,
                "wilson_hi": hi,
            }
        )

    lines += outcome_table(groups)

    # Every cell on its own (one training seed), with the success of each ranked checkpoint.
    lines += [
        "",
        "## Cells",
        "",
        "| cell | success % | 95% Wilson | per checkpoint % | train log (last step) |",
        "|---|---:|---|---|---|",
    ]
    cell_rows = []
    for c in sorted(cells, key=lambda c: c.data["cell_id"]):
        k, n = c.successes()
        lo, hi = wilson_interval(k, n)
        per_ckpt = ", ".join(
            f"{s}: {_pct(sum(e['success'] for e in c.data['checkpoints'][s]['episodes']) / len(c.data['checkpoints'][s]['episodes']))}"
            for s in c.data["checkpoints"]
        )
        last_log = (c.data.get("train_log_tail") or [""])[-1]
        # ACT logs its reconstruction loss as l1_loss; Diffusion Policy and pi0 only the total loss.
        loss_key = "l1_loss" if "l1_loss:" in last_log else "loss"
        keep = [
            f
            for f in last_log.split()
            if f.split(":")[0] in (loss_key, "contact_accuracy", "tactile_keep_ratio")
        ]
        lines.append(
            f"| {c.data['cell_id']} | {_pct(k / n)} | {_interval(lo, hi)} | {per_ckpt} | {' '.join(keep)} |"
        )
        cell_rows.append(
            {
                "cell_id": c.data["cell_id"],
                **c.data["cell"],
                "episodes": n,
                "success": k / n,
                "wilson_lo": lo,
                "wilson_hi": hi,
                "git_commit": c.data["git_commit"],
                "signature": c.data["signature"],
            }
        )

    # Paired differences against every other method of the same task and budget.
    lines += [
        "",
        "## Paired differences (same evaluation episodes, the training seeds both methods have)",
        "",
        "The 95% interval is over evaluation episodes. *With checkpoints and seeds* adds the run-to-run variance "
        "that interval leaves out, pooled over this report's cells ("
        + (
            noise.describe()
            if noise
            else f"n/a: fewer than {MIN_SEED_DF} degrees of freedom for the seed term, one per method with two "
            "seeds, k - 1 with k"
        )
        + "; `python benchmarks/grid_variance.py`).",
        "",
        "| task | demos | method | minus | training seeds | difference (points) | 95% interval | "
        "with checkpoints and seeds | episodes | per training seed |",
        "|---|---:|---|---|---|---:|---|---|---:|---|",
    ]
    by_setting: dict[tuple[str, int], list[str]] = defaultdict(list)
    for task, demos, method in groups:
        by_setting[(task, demos)].append(method)
    # (demos, a, b) -> per task: (training seeds, a's and b's scores on the paired episodes)
    across_tasks: dict[tuple[int, str, str], list[tuple[str, list[int], list[float], list[float]]]] = (
        defaultdict(list)
    )
    for (task, demos), methods in sorted(by_setting.items(), key=lambda kv: (kv[0][0], -kv[0][1])):
        ordered = method_order(methods)
        for i, a in enumerate(ordered):
            for b in ordered[:i]:
                cells_a, cells_b = groups[(task, demos, a)], groups[(task, demos, b)]
                paired = paired_scores(cells_a, cells_b)
                if paired is None:
                    continue
                common, xa, xb = paired
                across_tasks[(demos, a, b)].append((task, common, xa, xb))
                mean, lo, hi = paired_difference(xa, xb)
                lines.append(
                    f"| {task} | {demos} | {METHODS[a][0]} | {METHODS[b][0]} | "
                    f"{', '.join(map(str, common))} | {100 * mean:+.1f} | "
                    f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | {_widened(noise, mean, lo, hi, [len(common)])} | "
                    f"{len(xa)} | {per_seed_differences(cells_a, cells_b, common)} |"
                )
    lines += across_tasks_table(across_tasks, noise)

    lines += learning_curve_table(cells)

    # Touch ablations.
    lines += [
        "",
        "## Touch ablations at evaluation (last checkpoint, same episodes)",
        "",
        "| task | demos | method | ablation | success % | ablated % | drop (points) | 95% interval | episodes |",
        "|---|---:|---|---|---:|---:|---:|---|---:|",
    ]
    ablation_plot = []
    for key in sorted(groups, key=lambda k: (k[0], -k[1], method_order(METHODS).index(k[2]))):
        for ab, normal, ablated, drop, lo, hi, n in _ablation_rows(groups[key]):
            task, demos, method = key
            lines.append(
                f"| {task} | {demos} | {METHODS[method][0]} | {ab} | {_pct(normal)} | {_pct(ablated)} | "
                f"{100 * drop:+.1f} | [{100 * lo:+.1f}, {100 * hi:+.1f}] | {n} |"
            )
            # outcomes behind each bar: episodes x training seeds (for the plot's Wilson bars)
            ablation_plot.append((key, ab, normal, ablated, n * len(groups[key])))

    for baseline in compare_to:
        lines += comparison_table(groups, Path(baseline))
    lines += performance_table(results, cells)

    md = "\n".join(lines) + "\n"
    results.mkdir(parents=True, exist_ok=True)  # a grid whose cells so far are all pooled has no folder yet
    (results / "results.md").write_text(md)
    for name, rows in (("results.csv", csv_rows), ("results_cells.csv", cell_rows)):
        with (results / name).open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    if figures is not None:
        write_plots(cells, groups, Path(figures), ablation_plot)
    return md
