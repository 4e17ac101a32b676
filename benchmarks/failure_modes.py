"""Failure modes of the benchmark policies, by method and by each task's hidden variable.

Reads the committed per-episode results of benchmark grids (``<results_dir>/<grid>/cells/*.json``, one file
per cell: task x method x demos x training seed, each evaluated on the same env seeds) and writes a markdown
report and a plot. Episodes are pooled as the benchmark report pools them: over the cell's ranked
checkpoints and the method's training seeds. An episode's outcome is ``success``, the task's failure reason
(``crushed``, ``dropped``, ``jammed``, ``pressed``) or ``timeout`` (neither within the episode length).

The hidden variable is what each task randomises per episode and a camera cannot see:

- LiftBottle-v0: the grip force the bottle needs (``required_grip_force``, from its mass and friction);
- InsertTube-v0: how far off-centre the tube sits in the hand (``in_hand_offset``);
- PutBottleInShelf-v0: the shelf height inside the cubby (recomputed from the episode's env seed: the task
  does not record it; :func:`shelf_height`).

Rates carry 95% Wilson intervals (pooled episodes treated as independent draws, as in the benchmark report).

    python benchmarks/failure_modes.py --grids cpu_main cpu_lift_variants cpu_lift_ema cpu_lift_ema_seeds15 \
        taxels_window1 taxels_window10 taxels_ensembled taxels_replan taxels_tasks taxels_tasks_ensembled \
        taxels_tasks_replan
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from harness.stats import wilson_interval

REPO = Path(__file__).resolve().parent.parent
DEFAULT_GRIDS = (
    "cpu_main",
    "cpu_lift_variants",
    "cpu_lift_ema",
    "cpu_lift_ema_seeds15",
    "taxels_window1",
    "taxels_window10",
    "taxels_ensembled",
    "taxels_replan",
    "taxels_tasks",
    "taxels_tasks_ensembled",
    "taxels_tasks_replan",
)
SUCCESS, TIMEOUT = "success", "timeout"
# Plot colours of the outcomes (others get the next free colour of the cycle).
OUTCOME_COLOURS = {
    SUCCESS: "#4c9a2a",
    TIMEOUT: "#9e9e9e",
    "crushed": "#c0392b",
    "jammed": "#c0392b",
    "pressed": "#c0392b",
    "dropped": "#e69f00",
}


def env_task_rng(seed: int) -> np.random.Generator:
    """The generator a ``caat_tactile`` task draws its episode from after ``env.reset(seed=seed)``.

    Mirrors ``CaatTactileEnv.reset``: gymnasium seeds ``np_random`` with ``seed``, the env splits it into a
    task seed and a noise seed, and the task draws from ``default_rng(task_seed)``
    (tests/test_failure_modes.py checks this against the real env).
    """
    task_seed, _ = np.random.default_rng(seed).integers(0, 2**63 - 1, size=2)
    return np.random.default_rng(int(task_seed))


@functools.cache
def shelf_height(seed: int) -> float:
    """PutBottleInShelf-v0's shelf height (m) of env seed ``seed``: its third draw, after the cubby's x, y."""
    rng = env_task_rng(seed)
    rng.uniform(-0.03, 0.03)
    rng.uniform(0.06, 0.10)
    return float(rng.uniform(0.03, 0.09))


@dataclass(frozen=True)
class HiddenVariable:
    """A task's per-episode hidden variable and the bins it is reported in."""

    # Column and axis label.
    label: str
    # Unit of the bin edges (after `value`).
    unit: str
    # Episode record -> value in `unit`.
    value: Callable[[dict], float]
    # Bin edges in `unit` (the last bin is closed); a value outside them is an error.
    edges: tuple[float, ...]

    def bin_of(self, episode: dict) -> int:
        v = self.value(episode)
        if not self.edges[0] <= v <= self.edges[-1]:
            raise ValueError(
                f"{self.label} of env seed {episode['seed']} is {v:.4g} {self.unit}, outside the bins "
                f"{self.edges}: the task's randomisation changed; update HIDDEN_VARIABLES."
            )
        return min(int(np.searchsorted(self.edges, v, side="right")) - 1, len(self.edges) - 2)

    def bin_labels(self) -> list[str]:
        e = self.edges
        return [f"{_num(lo)}-{_num(hi)} {self.unit}" for lo, hi in zip(e[:-1], e[1:], strict=True)]


def _num(x: float) -> str:
    return f"{x:g}"


# Bin edges cover each task's whole randomisation range: the bottle's mass is log-uniform in [0.05, 1] kg and
# friction in [0.7, 1.0] (required force 0.24-7.0 N); the tube's offset is uniform in [-8, 8] mm; the shelf
# height uniform in [30, 90] mm (the touch-blind expert releases at 60 mm).
HIDDEN_VARIABLES: dict[str, HiddenVariable] = {
    "LiftBottle-v0": HiddenVariable(
        "required grip force", "N", lambda e: e["metrics"]["required_grip_force"], (0.0, 1.0, 2.0, 4.0, 7.5)
    ),
    "InsertTube-v0": HiddenVariable(
        "in-hand offset", "mm", lambda e: 1000 * e["metrics"]["in_hand_offset"], (0.0, 2.0, 4.0, 6.0, 8.0)
    ),
    "PutBottleInShelf-v0": HiddenVariable(
        "shelf height", "mm", lambda e: 1000 * shelf_height(e["seed"]), (30.0, 45.0, 60.0, 75.0, 90.0)
    ),
}


def outcome(episode: dict) -> str:
    if episode["success"]:
        return SUCCESS
    return episode.get("failure") or TIMEOUT


@dataclass
class MethodResult:
    """One method's episodes of one task in one grid, pooled over training seeds and ranked checkpoints."""

    label: str
    seeds: list[int] = field(default_factory=list)
    episodes: list[dict] = field(default_factory=list)

    def counts(self, episodes: list[dict] | None = None) -> Counter:
        return Counter(outcome(e) for e in (self.episodes if episodes is None else episodes))


@dataclass
class TaskResult:
    grid: str
    task: str
    # method key -> result, in the order the methods are reported.
    methods: dict[str, MethodResult]

    @property
    def hidden(self) -> HiddenVariable | None:
        return HIDDEN_VARIABLES.get(self.task)

    def outcomes(self) -> list[str]:
        """Success, then the failure reasons by their pooled frequency, then timeout."""
        total = sum((m.counts() for m in self.methods.values()), Counter())
        failures = sorted((o for o in total if o not in (SUCCESS, TIMEOUT)), key=lambda o: (-total[o], o))
        return [SUCCESS, *failures, *([TIMEOUT] if total[TIMEOUT] else [])]

    def main_failure(self) -> str | None:
        """The most frequent failure reason over all methods (None when every failure is a timeout)."""
        failures = [o for o in self.outcomes() if o not in (SUCCESS, TIMEOUT)]
        return failures[0] if failures else None

    def by_bin(self, method: MethodResult) -> list[list[dict]]:
        bins: list[list[dict]] = [[] for _ in self.hidden.edges[:-1]]
        for e in method.episodes:
            bins[self.hidden.bin_of(e)].append(e)
        return bins


def load_grid(results_dir: Path, grid: str) -> list[TaskResult]:
    """The grid's cells grouped by task and method (demo budget in the method's name when a grid has more
    than one)."""
    paths = sorted((results_dir / grid / "cells").glob("*.json"))
    if not paths:
        raise FileNotFoundError(
            f"no cell results under {results_dir / grid / 'cells'}: `--grids` takes grid names with results "
            f"in `--results_dir` ({sorted(p.name for p in results_dir.iterdir() if (p / 'cells').is_dir())})."
        )
    cells = [json.loads(p.read_text()) for p in paths]
    budgets = {c["cell"]["demos"] for c in cells}
    tasks: dict[str, dict[str, MethodResult]] = defaultdict(dict)
    for c in cells:
        key = c["cell"]["method"] if len(budgets) == 1 else f"{c['cell']['method']}@{c['cell']['demos']}"
        label = c["method_label"] if len(budgets) == 1 else f"{c['method_label']}, {c['cell']['demos']} demos"
        result = tasks[c["cell"]["task"]].setdefault(key, MethodResult(label))
        result.seeds.append(c["cell"]["seed"])
        for step in c["ranked_checkpoints"]:
            result.episodes.extend(c["checkpoints"][step]["episodes"])
    ordered = []
    for task in sorted(tasks):
        methods = tasks[task]
        # Camera-only first (the reference), the others by name.
        keys = sorted(methods, key=lambda k: (not k.startswith("camera_only"), k))
        ordered.append(TaskResult(grid, task, {k: methods[k] for k in keys}))
    return ordered


# ----------------------------------------------------------------------------------------------
# Markdown
# ----------------------------------------------------------------------------------------------
def rate_cell(k: int, n: int) -> str:
    if n == 0:
        return "n/a"
    lo, hi = wilson_interval(k, n)
    return f"{100 * k / n:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def outcome_table(result: TaskResult) -> list[str]:
    outcomes = result.outcomes()
    lines = [
        "| method | seeds | episodes | " + " | ".join(f"{o} %" for o in outcomes) + " |",
        "|---|---:|---:|" + "---:|" * len(outcomes),
    ]
    for m in result.methods.values():
        counts, n = m.counts(), len(m.episodes)
        cells = " | ".join(rate_cell(counts[o], n) for o in outcomes)
        lines.append(f"| {m.label} | {len(m.seeds)} | {n} | {cells} |")
    return lines


def bin_table(result: TaskResult, what: str) -> list[str]:
    """Rate of outcome ``what`` per hidden-variable bin and method; the header gives each bin's share of the
    evaluation episodes (the same env seeds for every method)."""
    hidden = result.hidden
    first = next(iter(result.methods.values()))
    shares = [len(b) / len(first.episodes) for b in result.by_bin(first)]
    header = [
        f"{label} ({100 * s:.0f}% of episodes)" for label, s in zip(hidden.bin_labels(), shares, strict=True)
    ]
    lines = ["| method | " + " | ".join(header) + " |", "|---|" + "---:|" * len(header)]
    for m in result.methods.values():
        cells = [rate_cell(sum(outcome(e) == what for e in b), len(b)) for b in result.by_bin(m)]
        lines.append(f"| {m.label} | " + " | ".join(cells) + " |")
    return lines


def task_section(result: TaskResult) -> list[str]:
    lines = [f"### {result.task} (`{result.grid}`)", "", "Outcomes, % of episodes [95% Wilson]:", ""]
    lines += outcome_table(result)
    hidden, main = result.hidden, result.main_failure()
    if hidden is None:
        return [*lines, "", f"No hidden variable is defined for {result.task}.", ""]
    for what in [o for o in (main, SUCCESS) if o]:
        lines += ["", f"`{what}` by {hidden.label}, % of the episodes in each bin [95% Wilson]:", ""]
        lines += bin_table(result, what)
    return [*lines, ""]


def markdown(results: list[TaskResult], command: str, plot_name: str) -> str:
    lines = [
        "# Failure modes by method and hidden variable",
        "",
        "How the benchmark policies fail, per task: the outcome shares of each method, and its most "
        "frequent failure and its success by the task's hidden variable (what the task randomises per "
        "episode and a camera cannot see: the grip force the bottle needs, the tube's offset in the hand, "
        "the shelf height). Episodes are pooled over each cell's ranked checkpoints and the method's "
        "training seeds; every method of a grid ran on the same evaluation env seeds. `timeout`: neither "
        "success nor a failure within the episode length.",
        "",
        "Made from the committed cell results with:",
        "",
        "```bash",
        command,
        "```",
        "",
        f"![failure modes]({plot_name})",
        "",
    ]
    for grid in dict.fromkeys(r.grid for r in results):
        lines += [f"## Grid `{grid}`", ""]
        for r in results:
            if r.grid == grid:
                lines += task_section(r)
    return "\n".join(lines).rstrip() + "\n"


# ----------------------------------------------------------------------------------------------
# Plot
# ----------------------------------------------------------------------------------------------
def plot(results: list[TaskResult], out: Path) -> None:
    """One row per (grid, task): outcome shares by method; the main failure and success by hidden bin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = dict.fromkeys(k for r in results for k in r.methods)
    palette = plt.get_cmap("tab10").colors
    colours = {k: palette[i % len(palette)] for i, k in enumerate(keys)}
    rows = len(results)
    fig, axes = plt.subplots(rows, 3, figsize=(17, 3.3 * rows + 0.6), squeeze=False)
    for ax_row, result in zip(axes, results, strict=True):
        _plot_outcomes(ax_row[0], result)
        main = result.main_failure()
        for ax, what in zip(ax_row[1:], (main, SUCCESS), strict=True):
            if result.hidden is None or what is None:
                ax.axis("off")
                continue
            _plot_bins(ax, result, what, colours)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.5 / fig.get_figheight()))
    fig.suptitle("Failure modes by method and hidden variable (95% Wilson intervals)", fontsize=13)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)


def _plot_outcomes(ax, result: TaskResult) -> None:
    methods = list(result.methods.values())
    outcomes = result.outcomes()
    spare = iter(["#0072b2", "#cc79a7", "#56b4e9", "#f0e442"])
    y = np.arange(len(methods))[::-1]
    left = np.zeros(len(methods))
    for o in outcomes:
        share = np.array([m.counts()[o] / len(m.episodes) for m in methods])
        ax.barh(y, 100 * share, left=100 * left, color=OUTCOME_COLOURS.get(o) or next(spare), label=o)
        for yi, lo, s in zip(y, left, share, strict=True):
            if s >= 0.07:
                ax.text(100 * (lo + s / 2), yi, f"{100 * s:.0f}", ha="center", va="center", fontsize=8)
        left += share
    ax.set_yticks(y, [m.label for m in methods], fontsize=8)
    ax.set_xlim(0, 100)
    ax.set_xlabel("% of episodes", fontsize=9)
    ax.set_title(f"{result.task}, grid {result.grid}: outcomes", fontsize=10, fontweight="bold")
    ax.legend(fontsize=7, ncol=len(outcomes), loc="lower center", bbox_to_anchor=(0.5, 1.1), frameon=False)


def _plot_bins(ax, result: TaskResult, what: str, colours: dict) -> None:
    hidden = result.hidden
    centres = np.arange(len(hidden.edges) - 1)
    width = 0.8 / len(result.methods)
    for i, (key, m) in enumerate(result.methods.items()):
        rates, lows, highs = [], [], []
        for b in result.by_bin(m):
            k, n = sum(outcome(e) == what for e in b), len(b)
            lo, hi = wilson_interval(k, n)
            rate = k / n if n else math.nan
            rates.append(100 * rate)
            # max(0, .): Wilson's bound at k = 0 or k = n may miss the rate by a rounding error.
            lows.append(100 * max(0.0, rate - lo) if n else 0.0)
            highs.append(100 * max(0.0, hi - rate) if n else 0.0)
        x = centres - 0.4 + width * (i + 0.5)
        ax.errorbar(
            x, rates, yerr=[lows, highs], fmt="o-", ms=4, lw=1.2, capsize=2, label=m.label, color=colours[key]
        )
    ax.set_xticks(centres, hidden.bin_labels(), fontsize=8)
    ax.set_xlabel(hidden.label, fontsize=9)
    ax.set_ylim(0, 100)
    ax.set_ylabel(f"{what} %", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title(f"{result.task}: {what} by {hidden.label}", fontsize=10)
    ax.legend(fontsize=7, loc="best")


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results_dir", type=Path, default=REPO / "benchmarks" / "results")
    ap.add_argument("--grids", nargs="+", default=list(DEFAULT_GRIDS), help="grid names under results_dir")
    ap.add_argument("--out_md", type=Path, default=REPO / "docs" / "results" / "failure_modes.md")
    ap.add_argument("--out_png", type=Path, default=REPO / "docs" / "results" / "failure_modes.png")
    args = ap.parse_args(argv)
    results = [r for grid in args.grids for r in load_grid(args.results_dir, grid)]
    command = "python benchmarks/failure_modes.py --grids " + " ".join(args.grids)
    plot(results, args.out_png)
    args.out_md.parent.mkdir(parents=True, exist_ok=True)
    plot_name = os.path.relpath(args.out_png.resolve(), args.out_md.parent.resolve())
    args.out_md.write_text(markdown(results, command, plot_name))
    print(f"wrote {args.out_md} and {args.out_png}", file=sys.stderr)


if __name__ == "__main__":
    main()
