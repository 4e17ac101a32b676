"""Matplotlib figures of a grid (needs the ``viz`` extra): what the paper shows as tables and curves.

- ``success_by_task.png``: success per task and method with 95% Wilson intervals (the paper's Table 1), at
  each task's largest demo budget;
- ``data_efficiency.png``: success vs demo budget per method (Fig. 4), one panel per task;
- ``dtm_ablation.png``: each fusion with and without Dynamic Tactile Masking (Table 3), where both exist;
- ``touch_use.png``: peak vs required grip force per evaluation episode, one panel per method (lift tasks);
- ``tactile_ablations.png``: success with real, frozen and shuffled touch for every tactile policy;
- ``learning_curve.png``: success vs training step per method (cells evaluated at every checkpoint);
- ``seed_differences.png``: each pair of methods' paired difference on every training seed, with the mean
  and its t interval over seeds, where two methods share at least ``MIN_SEEDS_FOR_SPREAD`` seeds.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from harness import variance
from harness.cells import curve_points, method_order, pooled_counts, pooled_success
from harness.grid import METHODS
from harness.stats import wilson_interval

DTM_PAIRS = {"concat_dtm": "concat", "gate_dtm": "gate", "caat_numerical_dtm": "caat_numerical"}
# With fewer shared training seeds a row of dots says nothing the report's per-seed column does not.
MIN_SEEDS_FOR_SPREAD = 3


def _pool(cells) -> tuple[float, float, float]:
    k, n, lo, hi = pooled_success(cells)
    return k / n, lo, hi


def seed_notes(counts: list[int]) -> list[str | None]:
    """Labels for plotted points pooled over ``counts`` training seeds each: a point with fewer seeds than the
    panel's most (a budget still being filled) says how many; the others need no label."""
    most = max(counts, default=0)
    return [f"{c} seed{'s' if c != 1 else ''}" if c < most else None for c in counts]


def _bars(ax, labels, values, los, his, colors=None):
    x = range(len(labels))
    err = [
        [max(0.0, v - lo) for v, lo in zip(values, los, strict=True)],
        [max(0.0, hi - v) for v, hi in zip(values, his, strict=True)],
    ]
    ax.bar(
        x,
        [100 * v for v in values],
        yerr=[[100 * e for e in err[0]], [100 * e for e in err[1]]],
        capsize=4,
        color=colors,
    )
    ax.set_xticks(list(x), labels, rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_ylabel("success %")


def write_plots(cells, groups, out: Path, ablation_rows) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    tasks = sorted({k[0] for k in groups})
    cmap = plt.get_cmap("tab10")
    color = {m: cmap(i % 10) for i, m in enumerate(METHODS)}

    def save(fig, name):
        path = out / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    # Success per task at the largest budget.
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        demos = max(k[1] for k in groups if k[0] == task)
        methods = method_order({k[2] for k in groups if k[:2] == (task, demos)})
        stats = [_pool(groups[(task, demos, m)]) for m in methods]
        _bars(
            ax,
            [METHODS[m][0] for m in methods],
            [s[0] for s in stats],
            [s[1] for s in stats],
            [s[2] for s in stats],
            [color[m] for m in methods],
        )
        ax.set_title(f"{task}, {demos} demos", fontsize=10)
    save(fig, "success_by_task.png")

    # Data efficiency.
    budgets = {task: sorted({k[1] for k in groups if k[0] == task}) for task in tasks}
    if any(len(b) > 1 for b in budgets.values()):
        fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.6), squeeze=False)
        for ax, task in zip(axes[0], tasks, strict=True):
            lines = {}
            for m in method_order({k[2] for k in groups if k[0] == task}):
                pts = [(d, _pool(groups[(task, d, m)])) for d in budgets[task] if (task, d, m) in groups]
                if len(pts) >= 2:
                    lines[m] = pts
            points = [(m, d) for m, pts in lines.items() for d, _ in pts]
            notes = dict(zip(points, seed_notes([len(groups[(task, d, m)]) for m, d in points]), strict=True))
            for m, pts in lines.items():
                xs = [d for d, _ in pts]
                ys = [100 * s[0] for _, s in pts]
                err = [
                    [100 * max(0.0, s[0] - s[1]) for _, s in pts],
                    [100 * max(0.0, s[2] - s[0]) for _, s in pts],
                ]
                ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=METHODS[m][0], color=color[m])
                for x, y in zip(xs, ys, strict=True):
                    if notes[(m, x)]:
                        ax.annotate(
                            notes[(m, x)],
                            (x, y),
                            xytext=(-4, 7),
                            textcoords="offset points",
                            ha="right",
                            fontsize=7,
                            color=color[m],
                        )
            ax.set_xlabel("demonstrations")
            ax.set_ylabel("success %")
            ax.set_ylim(0, 100)
            ax.set_title(task, fontsize=10)
            ax.legend(fontsize=7)
        save(fig, "data_efficiency.png")

    # DTM ablation.
    pairs = [
        (task, d, with_dtm, without)
        for (task, d, with_dtm) in groups
        for without in [DTM_PAIRS.get(with_dtm)]
        if without and (task, d, without) in groups
    ]
    if pairs:
        # One group per fusion (and task / budget), its bars side by side: with DTM solid, without hatched.
        fig, ax = plt.subplots(figsize=(1.5 * len(pairs) + 2.5, 3.8))
        width = 0.38
        pairs.sort(key=lambda p: (p[0], p[1], list(METHODS).index(p[2])))
        for i, (task, d, a, b) in enumerate(pairs):
            for offset, m, hatch in ((-width / 2, a, None), (width / 2, b, "//")):
                cs = groups[(task, d, m)]
                v, lo, hi = _pool(cs)
                ax.bar(
                    i + offset,
                    100 * v,
                    width,
                    yerr=[[100 * max(0.0, v - lo)], [100 * max(0.0, hi - v)]],
                    capsize=4,
                    color=color[a],
                    hatch=hatch,
                    edgecolor="black",
                    linewidth=0.6,
                )
                seeds = len({c.data["cell"]["seed"] for c in cs})
                ax.text(
                    i + offset,
                    100 * hi + 1.5,
                    f"{100 * v:.1f}\n({seeds}s)",
                    ha="center",
                    va="bottom",
                    fontsize=7,
                )
        labels = [f"{METHODS[a][0].removesuffix(' + DTM')}\n{task}, {d} demos" for task, d, a, _ in pairs]
        ax.set_xticks(range(len(pairs)), labels, fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_ylabel("success %")
        ax.legend(
            handles=[
                Patch(facecolor="white", edgecolor="black", label="with DTM"),
                Patch(facecolor="white", edgecolor="black", hatch="//", label="without DTM"),
            ],
            fontsize=8,
            loc="upper right",
        )
        ax.set_title("Dynamic Tactile Masking on / off (95% Wilson; s = training seeds)")
        save(fig, "dtm_ablation.png")

    # Touch use: peak vs required grip force per episode.
    lift = [
        (k, cs)
        for k, cs in groups.items()
        if cs[0].ranked_episodes()[0] and "required_grip_force" in cs[0].ranked_episodes()[0][0]["metrics"]
    ]
    if lift:
        task, demos = sorted({(k[0], k[1]) for k, _ in lift}, key=lambda x: -x[1])[0]
        panels = [(k, cs) for k, cs in lift if k[:2] == (task, demos)]
        panels.sort(key=lambda kc: list(METHODS).index(kc[0][2]))
        fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 3.4), squeeze=False, sharey=True)
        for ax, (k, cs) in zip(axes[0], panels, strict=True):
            eps = [e for c in cs for e in c.ranked_episodes()[-1]]
            for ok, mark in ((True, "o"), (False, "x")):
                pts = [
                    (e["metrics"]["required_grip_force"], e["metrics"]["peak_grip_force"])
                    for e in eps
                    if e["success"] == ok
                ]
                if pts:
                    ax.scatter(
                        *zip(*pts, strict=True),
                        s=8,
                        marker=mark,
                        alpha=0.6,
                        label="success" if ok else "failure",
                        color=color[k[2]] if ok else "k",
                    )
            hi = max(max(e["metrics"]["required_grip_force"], 1e-3) for e in eps)
            ax.plot([0, hi], [0, hi], "--", color="grey", lw=0.8, label="peak = required")
            ax.set_title(f"{METHODS[k[2]][0]}", fontsize=9)
            ax.set_xlabel("required grip force (N)")
            ax.legend(fontsize=7)
        axes[0][0].set_ylabel("peak grip force (N)")
        fig.suptitle(f"{task}, {demos} demos, last checkpoint", fontsize=10)
        save(fig, "touch_use.png")

    # Tactile ablations.
    if ablation_rows:
        by_key = defaultdict(dict)
        trials = {}
        for key, ab, normal, ablated, n in ablation_rows:
            by_key[key]["real touch"] = normal
            by_key[key][ab] = ablated
            trials[key] = n
        keys = sorted(by_key, key=lambda k: (k[0], -k[1], list(METHODS).index(k[2])))
        conditions = ["real touch", "frozen", "shuffled"]
        fig, ax = plt.subplots(figsize=(2.2 * len(keys) + 2, 3.6))
        width = 0.8 / len(conditions)
        for j, cond in enumerate(conditions):
            xs = [i + j * width for i in range(len(keys))]
            values = [by_key[k].get(cond, float("nan")) for k in keys]
            bounds = [
                wilson_interval(round(v * trials[k]), trials[k]) for v, k in zip(values, keys, strict=True)
            ]
            err = [
                [100 * max(0.0, v - lo) for v, (lo, _) in zip(values, bounds, strict=True)],
                [100 * max(0.0, hi - v) for v, (_, hi) in zip(values, bounds, strict=True)],
            ]
            ax.bar(xs, [100 * v for v in values], width, yerr=err, capsize=3, label=cond)
        ax.set_xticks(
            [i + width for i in range(len(keys))],
            [f"{METHODS[k[2]][0]}\n{k[0]} {k[1]}" for k in keys],
            fontsize=7,
        )
        ax.set_ylabel("success %")
        ax.set_ylim(0, 100)
        ax.legend(fontsize=8)
        # Wrapped: with one or two methods the figure is narrower than the one-line title.
        ax.set_title("Success with the tactile input ablated\nat evaluation (same episodes)", fontsize=10)
        save(fig, "tactile_ablations.png")

    # Learning curve (cells evaluated at more than the ranked checkpoints): the pooled success with its
    # Wilson band, and each training seed as a thin line (the spread the band does not show).
    curve = curve_points(cells)
    if curve:
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        seeds = set()
        for (task, d, m), points in sorted(curve.items()):
            steps = sorted(points)
            pooled = [pooled_counts(points[s]) for s in steps]
            ys = [100 * k / n for k, n in pooled]
            bands = [wilson_interval(k, n) for k, n in pooled]
            label = f"{METHODS[m][0]} ({task}, {d})"
            ax.plot(steps, ys, marker="o", label=label, color=color[m])
            ax.fill_between(
                steps, [100 * b[0] for b in bands], [100 * b[1] for b in bands], color=color[m], alpha=0.15
            )
            for seed in sorted({seed for s in steps for seed in points[s]}):
                seeds.add(seed)
                xs = [s for s in steps if seed in points[s]]
                ax.plot(
                    xs,
                    [100 * points[s][seed][0] / points[s][seed][1] for s in xs],
                    color=color[m],
                    lw=0.7,
                    alpha=0.5,
                )
        ax.set_xlabel("training step")
        ax.set_ylabel("success %")
        ax.set_ylim(0, 100)
        ax.legend(fontsize=7)
        ax.set_title(
            f"Success vs training step: pooled over training seeds {sorted(seeds)} (95% Wilson band),\n"
            "thin lines per seed; the same evaluation episodes at every point",
            fontsize=8,
        )
        save(fig, "learning_curve.png")

    # Per-seed paired differences: whether a pooled difference is carried by every seed or by a few.
    seeded = variance.by_seed(cells)
    rows = []
    for task, demos in sorted({k[:2] for k in seeded}, key=lambda td: (td[0], -td[1])):
        ordered = method_order({k[2] for k in seeded if k[:2] == (task, demos)})
        for i, a in enumerate(ordered):
            for b in ordered[:i]:
                diffs = variance.seed_differences(seeded, task, demos, a, b)
                if len(diffs) >= MIN_SEEDS_FOR_SPREAD:
                    mean, (lo, hi) = variance.seed_t_interval(list(diffs.values()))
                    rows.append(
                        (
                            f"{METHODS[a][0]}\nminus {METHODS[b][0]}\n{task}, {demos} demos, {len(diffs)} seeds",
                            diffs,
                            mean,
                            lo,
                            hi,
                        )
                    )
    if rows:
        fig, ax = plt.subplots(figsize=(7.0, 1.0 + 0.9 * len(rows)))
        for y, (_, diffs, mean, lo, hi) in enumerate(rows):
            # Three vertical offsets keep seeds with close differences apart.
            offsets = [0.15 * ((j % 3) - 1) for j in range(len(diffs))]
            ax.scatter(
                [100 * d for d in diffs.values()], [y + o for o in offsets], s=14, color="0.45", zorder=2
            )
            ax.errorbar(
                100 * mean,
                y,
                xerr=[[100 * (mean - lo)], [100 * (hi - mean)]],
                fmt="D",
                color="black",
                capsize=4,
                zorder=3,
            )
        ax.axvline(0.0, color="0.6", lw=0.8, ls="--", zorder=1)
        ax.set_yticks(range(len(rows)), [r[0] for r in rows], fontsize=7)
        ax.set_ylim(len(rows) - 0.5, -0.5)
        ax.set_xlabel("success difference (points)")
        ax.set_title(
            "Paired difference on each training seed (dots),\n"
            "mean with its 95% t interval over the seeds (black)",
            fontsize=9,
        )
        save(fig, "seed_differences.png")
    return written
