"""A finished cell's JSON and the ways of pooling cells that the report, the plots and the variance share."""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

from harness.grid import METHODS
from harness.stats import wilson_interval


@dataclass
class CellResult:
    data: dict

    @property
    def key(self) -> tuple[str, int, str]:
        c = self.data["cell"]
        return c["task"], c["demos"], c["method"]

    def ranked_episodes(self) -> list[list[dict]]:
        return [self.data["checkpoints"][s]["episodes"] for s in self.data["ranked_checkpoints"]]

    def successes(self) -> tuple[int, int]:
        eps = [e for ck in self.ranked_episodes() for e in ck]
        return sum(e["success"] for e in eps), len(eps)

    def episode_scores(self) -> dict[int, float]:
        """Env seed -> success averaged over the ranked checkpoints."""
        scores: dict[int, list[float]] = defaultdict(list)
        for ck in self.ranked_episodes():
            for e in ck:
                scores[e["seed"]].append(float(e["success"]))
        return {s: sum(v) / len(v) for s, v in scores.items()}


def load_cells(results: Path) -> list[CellResult]:
    cells = []
    for path in sorted((results / "cells").glob("*.json")):
        cells.append(CellResult(json.loads(path.read_text())))
    return cells


def pooled_success(cells: list[CellResult]) -> tuple[int, int, float, float]:
    """Successes and episodes pooled over cells (seeds) and ranked checkpoints, with the Wilson bounds."""
    k = sum(c.successes()[0] for c in cells)
    n = sum(c.successes()[1] for c in cells)
    return (k, n, *wilson_interval(k, n))


def method_order(methods) -> list[str]:
    return [m for m in METHODS if m in methods]


def group_cells(cells: list[CellResult]) -> dict[tuple[str, int, str], list[CellResult]]:
    groups: dict[tuple[str, int, str], list[CellResult]] = defaultdict(list)
    for c in cells:
        groups[c.key].append(c)
    return groups


def pooled_scores(cells: list[CellResult]) -> dict[int, float]:
    """Env seed -> success averaged over every cell (training seed) and ranked checkpoint."""
    per_seed: dict[int, list[float]] = defaultdict(list)
    for c in cells:
        for s, v in c.episode_scores().items():
            per_seed[s].append(v)
    return {s: sum(v) / len(v) for s, v in per_seed.items()}


def curve_points(
    cells: list[CellResult],
) -> dict[tuple[str, int, str], dict[int, dict[int, tuple[int, int]]]]:
    """(task, demos, method) -> step -> training seed -> (successes, episodes), for the cells evaluated at more
    checkpoints than they rank (`--curve` or the grid's `curve_checkpoints`)."""
    points: dict = defaultdict(lambda: defaultdict(dict))
    for c in cells:
        if len(c.data["checkpoints"]) <= len(c.data["ranked_checkpoints"]):
            continue
        for step, ck in c.data["checkpoints"].items():
            eps = ck["episodes"]
            points[c.key][int(step)][c.data["cell"]["seed"]] = (sum(e["success"] for e in eps), len(eps))
    return points


def pooled_counts(per_seed: dict[int, tuple[int, int]]) -> tuple[int, int]:
    """Training seed -> (successes, episodes) at one step: the totals over seeds."""
    return sum(k for k, _ in per_seed.values()), sum(n for _, n in per_seed.values())


def paired_scores(
    cells_a: list[CellResult], cells_b: list[CellResult]
) -> tuple[list[int], list[float], list[float]] | None:
    """Two methods' cells of one task and budget on the training seeds both have (a seed only one has would
    compare different training runs): (those seeds, a's and b's per-episode scores on the episodes both
    evaluated, in episode order); None without a common seed."""
    common = {c.data["cell"]["seed"] for c in cells_a} & {c.data["cell"]["seed"] for c in cells_b}
    if not common:
        return None
    sa = pooled_scores([c for c in cells_a if c.data["cell"]["seed"] in common])
    sb = pooled_scores([c for c in cells_b if c.data["cell"]["seed"] in common])
    episodes = sorted(set(sa) & set(sb))
    return sorted(common), [sa[e] for e in episodes], [sb[e] for e in episodes]
