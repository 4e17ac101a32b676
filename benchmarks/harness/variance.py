"""How much of a grid's spread is training seeds and checkpoints, beyond the episodes: variance components
from finished cells, and what they do to the paired differences the reports print.

The reports' intervals are over evaluation episodes: each episode's score averages the method's training
seeds and ranked checkpoints, so a different draw of training seeds is not in them. With 2 seeds per method
a per-grid seed variance cannot be estimated from one method; pooled over every (task, method) of the grids
given it can. For a cell (one training seed) with ranked checkpoints k1, k2 evaluated on the same N episodes:

- checkpoint: d = r(k2) - r(k1); E[d^2] = 2 var_ckpt + var_e(y_k2 - y_k1) / N (the second term: episode
  noise, estimated from the episodes themselves);
- seed: D = mean_k r(seed b) - mean_k r(seed a) for the same method, each a mean over C ranked checkpoints;
  E[D^2] = 2 var_seed + 2 var_ckpt / C + var_e(ybar_b - ybar_a) / N. A method with k > 2 seeds contributes
  the mean of this over its k (k - 1) / 2 seed pairs (the sample variance of its seed means, less the noise
  terms) with k - 1 degrees of freedom.

Both are pooled (one degree of freedom per checkpoint pair / per extra seed) and truncated at 0. A paired difference
between two methods with S seeds each then has, beside the report's episode variance, the seed-and-checkpoint
variance 2 (var_seed + var_ckpt / C) / S. ``main`` prints the components and, for the requested method
pairs, the reports' interval next to one that adds that term (t quantile with the pooled degrees of freedom),
and how many seeds per method would resolve a 5- or 10-point difference at 80% power at that row's measured
noise (``seeds_needed``). A second table gives the plain alternative that assumes nothing about the
components: the t interval over the per-seed differences (``per_seed_difference``; one value per shared training
seed, the two methods' success over the same episodes and ranked checkpoints, seeds - 1 degrees of freedom).

    python benchmarks/grid_variance.py --results benchmarks/results/cpu_main benchmarks/results/cpu_lift_variants

Assumptions, said plainly: one seed variance for every task and method (pooled), seed effects of different
methods independent (a shared training seed number may correlate them; then the paired term is smaller), and
the episode part of a difference held at its 2-seed value.
"""

from __future__ import annotations

import argparse
import itertools
import math
import statistics
import sys
from collections import defaultdict
from pathlib import Path

from harness.cells import CellResult, load_cells, paired_scores
from harness.grid import METHODS
from harness.stats import paired_difference

# Two-sided 95% t quantiles by degrees of freedom (normal beyond 30); scipy is not a dependency.
_T95 = {1: 12.71, 2: 4.30, 3: 3.18, 4: 2.78, 5: 2.57, 6: 2.45, 7: 2.36, 8: 2.31, 9: 2.26, 10: 2.23}
_T95 |= {11: 2.20, 12: 2.18, 13: 2.16, 14: 2.14, 15: 2.13, 16: 2.12, 17: 2.11, 18: 2.10, 19: 2.09, 20: 2.09}
_T95 |= {25: 2.06, 30: 2.04}


# The sizing column: seeds per method that resolve a paired difference of these sizes (points) at this power.
SIZING_POINTS = (5, 10)
SIZING_POWER = 0.8


def t95(df: int) -> float:
    if df <= 0:
        raise ValueError(f"t95 needs at least one degree of freedom, got {df}.")
    if df > 30:
        return 1.96
    return _T95[max(k for k in _T95 if k <= df)]  # between tabulated values: the larger quantile


def checkpoint_rates(cell: CellResult, from_step: int | None = None) -> list[dict[int, float]]:
    """Env seed -> success (0/1) per ranked checkpoint, in step order; with ``from_step``, per evaluated
    checkpoint at or after that step instead (a learning-curve cell evaluates every checkpoint)."""
    if from_step is None:
        steps = cell.data["ranked_checkpoints"]
    else:
        steps = [s for s in cell.data["checkpoints"] if int(s) >= from_step]
    return [
        {e["seed"]: float(e["success"]) for e in cell.data["checkpoints"][s]["episodes"]}
        for s in sorted(steps, key=int)
    ]


def _var_mean_of_differences(a: dict[int, float], b: dict[int, float]) -> tuple[float, float]:
    """(mean of b - a over the shared episodes, variance of that mean from the episodes)."""
    if sorted(a) != sorted(b):
        raise ValueError("cells compared must be evaluated on the same episodes (env seeds)")
    diffs = [b[s] - a[s] for s in a]
    return statistics.mean(diffs), statistics.variance(diffs) / len(diffs)


def by_seed(cells) -> dict[tuple[str, int, str], dict[int, CellResult]]:
    """(task, demos, method) -> training seed -> cell.

    A cell found twice (pooled copies: the same settings) is kept once. Cells of a method trained with other
    settings than the first ones seen (another grid's overrides, e.g. a learning rate of its own) are other
    runs, not copies: they form a group of their own, keyed ``"<method>@<grid>"``, so that they count in the
    variance components and ``--pairs`` still compares the first settings found.
    """
    groups: dict[tuple[str, int, str], dict[int, CellResult]] = defaultdict(dict)
    settings: dict[tuple[str, int, str], object] = {}
    for cell in cells:
        key = cell.key
        signature = cell.data.get("signature")
        if settings.setdefault(key, signature) != signature:
            key = (key[0], key[1], f"{key[2]}@{cell.data['grid']}")
        groups[key].setdefault(cell.data["cell"]["seed"], cell)
    return groups


def collect(results: list[Path]) -> dict[tuple[str, int, str], dict[int, CellResult]]:
    """:func:`by_seed` over the finished cells of several results folders."""
    cells = []
    for folder in results:
        found = load_cells(folder)
        if not found:
            raise FileNotFoundError(f"no finished cells under {folder / 'cells'}")
        cells += found
    return by_seed(cells)


def components(groups, task: str | None = None, from_step: int | None = None) -> dict[str, float]:
    """Pooled checkpoint and seed variances (fractions squared) of ``groups``' cells (of ``task`` only if
    given), with their degrees of freedom and the raw (untruncated) seed estimate. The checkpoint term uses
    each pair of consecutive ranked checkpoints (``from_step``: of evaluated checkpoints from that step); pairs
    evaluated on different episodes are left out."""
    if task is not None:
        groups = {k: v for k, v in groups.items() if k[0] == task}
    ckpt_terms, seed_terms = [], []
    for seeds in groups.values():
        for cell in seeds.values():
            rates = checkpoint_rates(cell, from_step)
            for earlier, later in zip(rates, rates[1:], strict=False):
                if sorted(earlier) != sorted(later):
                    continue  # evaluated on other episodes: not a paired checkpoint difference
                d, noise = _var_mean_of_differences(earlier, later)
                ckpt_terms.append((d * d - noise) / 2)
    var_ckpt = max(0.0, statistics.mean(ckpt_terms)) if ckpt_terms else float("nan")
    groups_with_seeds = 0
    for seeds in groups.values():
        scores = {s: cell.episode_scores() for s, cell in seeds.items()}
        ranked = {s: len(cell.data["ranked_checkpoints"]) for s, cell in seeds.items()}
        # Seeds evaluated on other episodes than their siblings make no paired seed difference: each set of
        # seeds sharing one episode list is a sample of its own.
        by_episodes: dict[tuple[int, ...], list[int]] = defaultdict(list)
        for s in sorted(seeds):
            by_episodes[tuple(sorted(scores[s]))].append(s)
        samples = [sample for sample in by_episodes.values() if len(sample) >= 2]
        groups_with_seeds += bool(samples)
        for sample in samples:
            terms = []
            for sa, sb in itertools.combinations(sample, 2):
                d, noise = _var_mean_of_differences(scores[sa], scores[sb])
                # Each seed's mean over its C ranked checkpoints carries var_ckpt / C of checkpoint noise.
                terms.append((d * d - noise - var_ckpt * (1 / ranked[sa] + 1 / ranked[sb])) / 2)
            # k seeds: the mean over their k (k - 1) / 2 pairs is the sample variance of the seed means (less
            # the noise terms), with k - 1 degrees of freedom; for two seeds it is the single pair.
            seed_terms.append((statistics.mean(terms), len(sample) - 1))
    df_seed = sum(df for _, df in seed_terms)
    raw_seed = sum(t * df for t, df in seed_terms) / df_seed if seed_terms else float("nan")
    return {
        "var_ckpt": var_ckpt,
        "var_seed": max(0.0, raw_seed) if seed_terms else float("nan"),
        "raw_var_seed": raw_seed,
        "df_ckpt": len(ckpt_terms),
        "df_seed": df_seed,
        "seed_groups": groups_with_seeds,
    }


def seed_aware_difference(groups, task, demos, a, b, comp):
    """(mean difference a - b, report interval, interval with the seed-and-checkpoint term, seeds, that term's
    variance)."""
    ca, cb = groups[(task, demos, a)], groups[(task, demos, b)]
    common = sorted(set(ca) & set(cb))
    if not common:
        raise ValueError(f"{a} and {b} share no training seed on {task} / {demos} demos")
    checkpoints = min(len(c[s].data["ranked_checkpoints"]) for c in (ca, cb) for s in common)
    _, xa, xb = paired_scores(list(ca.values()), list(cb.values()))  # the report's pairing
    mean, lo, hi = paired_difference(xa, xb)
    extra = run_variance(comp, len(common), checkpoints)
    return mean, (lo, hi), widen(mean, lo, hi, extra, comp), common, extra


def seed_differences(groups, task, demos, a, b) -> dict[int, float]:
    """Training seed -> a's success minus b's on that seed (a fraction), over the episodes both cells were
    evaluated on and their ranked checkpoints, for every seed both methods have, in seed order."""
    ca, cb = groups[(task, demos, a)], groups[(task, demos, b)]
    return {
        s: _var_mean_of_differences(cb[s].episode_scores(), ca[s].episode_scores())[0]
        for s in sorted(set(ca) & set(cb))
    }


def per_seed_difference(groups, task, demos, a, b) -> tuple[float, tuple[float, float], list[int]]:
    """(mean over the shared training seeds of a's success minus b's, its 95% t interval with seeds - 1
    degrees of freedom, the seeds). Each seed's difference is over the episodes both cells were evaluated on
    and their ranked checkpoints, so the interval holds every noise term (episodes, checkpoints, seeds)
    without modelling them, at the price of few degrees of freedom."""
    by_seed_diff = seed_differences(groups, task, demos, a, b)
    common = list(by_seed_diff)
    if len(common) < 2:
        raise ValueError(
            f"{a} and {b} share {len(common)} training seed(s) on {task} / {demos} demos; a t interval needs 2"
        )
    return *seed_t_interval(list(by_seed_diff.values())), common


def seed_t_interval(diffs: list[float]) -> tuple[float, tuple[float, float]]:
    """(mean of per-seed differences, its 95% t interval with len(diffs) - 1 degrees of freedom)."""
    mean = statistics.mean(diffs)
    half = t95(len(diffs) - 1) * statistics.stdev(diffs) / math.sqrt(len(diffs))
    return mean, (mean - half, mean + half)


def run_variance(comp: dict[str, float], seeds: int, checkpoints: int) -> float:
    """Seed-and-checkpoint variance of a paired difference between two methods with ``seeds`` training seeds
    x ``checkpoints`` ranked checkpoints each (fractions squared)."""
    return 2 * (comp["var_seed"] + comp["var_ckpt"] / checkpoints) / seeds


def seeds_needed(difference: float, variance_per_seed: float, power: float = 0.8) -> int:
    """Training seeds per method for a two-sided 5% test of a paired difference of ``difference`` (a
    fraction) to reach ``power``, when the difference's variance with S seeds per method is
    ``variance_per_seed / S`` (seed, checkpoint and episode terms of one seed; normal approximation:
    S = (z_0.975 + z_power)^2 variance_per_seed / difference^2, rounded up; the t quantile asks a little more)."""
    if difference <= 0:
        raise ValueError(f"seeds_needed: difference must be > 0, got {difference}.")
    if not 0.5 <= power < 1:
        raise ValueError(f"seeds_needed: power must be in [0.5, 1), got {power}.")
    normal = statistics.NormalDist()
    z = normal.inv_cdf(0.975) + normal.inv_cdf(power)
    return max(1, math.ceil(z * z * variance_per_seed / difference**2 - 1e-9))


def widen(mean: float, lo: float, hi: float, extra: float, comp: dict[str, float]) -> tuple[float, float]:
    """A normal 95% episode interval [lo, hi] around ``mean`` with the variance ``extra`` added, at the t
    quantile of the pooled seed term's degrees of freedom."""
    se_episodes = (hi - lo) / (2 * 1.96)
    half = t95(comp["df_seed"]) * math.sqrt(se_episodes**2 + extra)
    return mean - half, mean + half


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="grid_variance.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--results", nargs="+", type=Path, required=True, help="grid results folders")
    ap.add_argument(
        "--checkpoints_from",
        type=int,
        default=None,
        help="estimate the checkpoint term from every evaluated checkpoint at or after this step (learning-curve "
        "cells) instead of the ranked ones",
    )
    ap.add_argument(
        "--pairs",
        nargs="*",
        default=["caat_numerical_dtm:concat_dtm", "caat_numerical_dtm:gate_dtm", "gate_dtm:concat_dtm"],
        help="method pairs a:b (a minus b) to print for every task / budget that has both",
    )
    args = ap.parse_args(argv)
    groups = collect(args.results)
    comp = components(groups, from_step=args.checkpoints_from)
    pct = lambda v: 100 * math.sqrt(v)  # noqa: E731  (SD in points)
    print(
        f"Cells: {sum(len(s) for s in groups.values())} in {len(groups)} (task, demos, method) groups from "
        f"{', '.join(str(r) for r in args.results)}\n"
    )
    print("| component | SD (points) | pooled from |")
    print("|---|---:|---|")
    print(
        f"| checkpoint (within a run, beyond episode noise) | {pct(comp['var_ckpt']):.1f} | {comp['df_ckpt']} checkpoint pairs |"
    )
    print(
        f"| training seed (a run's checkpoint mean, beyond checkpoints and episodes) | {pct(comp['var_seed']):.1f} "
        f"| {comp['seed_groups']} methods with 2 or more seeds ({comp['df_seed']} degrees of freedom) |"
    )
    print(f"| (raw seed variance before truncation at 0: {1e4 * comp['raw_var_seed']:+.1f} points^2) | | |")
    for task in sorted({k[0] for k in groups}):
        per_task = components(groups, task, args.checkpoints_from)
        print(
            f"| checkpoint, {task} only | {pct(per_task['var_ckpt']):.1f} | {per_task['df_ckpt']} checkpoint pairs |"
        )
    for s in (2, 4, 8):
        sd = 100 * math.sqrt(2 * (comp["var_seed"] + comp["var_ckpt"] / 2) / s)
        print(
            f"| seeds and checkpoints in a paired difference, {s} seeds x 2 checkpoints per method | {sd:.1f} | |"
        )
    print(
        "\n| task | demos | difference | points | report's 95% (episodes) | with seeds and checkpoints | seeds "
        f"| seeds per method for {SIZING_POINTS[0]} / {SIZING_POINTS[1]} points ({SIZING_POWER:.0%} power) |"
    )
    print("|---|---:|---|---:|---|---|---|---:|")

    def sizing(variance_per_seed: float) -> str:
        if math.isnan(variance_per_seed):
            return "n/a"
        return " / ".join(str(seeds_needed(p / 100, variance_per_seed, SIZING_POWER)) for p in SIZING_POINTS)

    for pair in args.pairs:
        a, b = pair.split(":")
        for unknown in {a, b} - set(METHODS):
            sys.exit(f"--pairs: unknown method {unknown!r}; methods are {sorted(METHODS)}")
        where = sorted({(t, d) for (t, d, m) in groups if m == a and (t, d, b) in groups})
        rows = []
        for task, demos in where:
            mean, (lo, hi), (slo, shi), seeds, extra = seed_aware_difference(groups, task, demos, a, b, comp)
            se_episodes = (hi - lo) / (2 * 1.96)
            # One seed's share: the episode term measured with S seeds is (per seed) / S, as is the run term.
            per_seed = len(seeds) * (se_episodes**2 + extra)
            rows.append((mean, se_episodes, extra, per_seed))
            print(
                f"| {task} | {demos} | {METHODS[a][0]} minus {METHODS[b][0]} | {100 * mean:+.1f} | "
                f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | [{100 * slo:+.1f}, {100 * shi:+.1f}] | "
                f"{', '.join(map(str, seeds))} | {sizing(per_seed)} |"
            )
        if len(rows) > 1:
            # The mean of the tasks' differences (equal episodes per task): variances add with weight 1/T^2.
            t = len(rows)
            mean = sum(r[0] for r in rows) / t
            se_episodes = math.sqrt(sum(r[1] ** 2 for r in rows)) / t
            lo, hi = mean - 1.96 * se_episodes, mean + 1.96 * se_episodes
            wlo, whi = widen(mean, lo, hi, sum(r[2] for r in rows) / t**2, comp)
            per_seed = sum(r[3] for r in rows) / t**2
            print(
                f"| mean of {t} tasks | | {METHODS[a][0]} minus {METHODS[b][0]} | {100 * mean:+.1f} | "
                f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | [{100 * wlo:+.1f}, {100 * whi:+.1f}] | | "
                f"{sizing(per_seed)} (each task) |"
            )
    print(
        "\n| task | demos | difference | seeds | mean of the per-seed differences | 95% t interval "
        "(seeds - 1 degrees of freedom) |"
    )
    print("|---|---:|---|---:|---:|---|")
    for pair in args.pairs:
        a, b = pair.split(":")
        for task, demos in sorted({(t, d) for (t, d, m) in groups if m == a and (t, d, b) in groups}):
            if len(set(groups[(task, demos, a)]) & set(groups[(task, demos, b)])) < 2:
                continue  # one shared seed: no spread to estimate
            mean, (lo, hi), seeds = per_seed_difference(groups, task, demos, a, b)
            print(
                f"| {task} | {demos} | {METHODS[a][0]} minus {METHODS[b][0]} | {len(seeds)} | {100 * mean:+.1f} | "
                f"[{100 * lo:+.1f}, {100 * hi:+.1f}] |"
            )


if __name__ == "__main__":
    main()
