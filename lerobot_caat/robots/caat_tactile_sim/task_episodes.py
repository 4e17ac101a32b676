"""Bookkeeping of the sim robot's task episodes: what each one did and how it ended."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

# How a task episode ended: the task's success or failure, its step budget, or the robot's disconnect.
ENDS = ("success", "failure", "timeout", "interrupted")


@dataclass
class TaskEpisodeOutcome:
    """One task episode of a ``caat_tactile_sim`` robot (a JSON line of ``--robot.outcomes_path``)."""

    task: str
    episode: int  # index of the task episode since connect()
    seed: int  # its reset seed
    end: str = ""  # one of ENDS
    success: bool = False
    failure: str = ""  # the task's failure mode ("crushed", "dropped", ...), "" otherwise
    steps: int = 0  # control steps run
    start_step: int = 0  # robot control steps (since connect) before this episode's first step
    started_in_contact: bool = False
    contact_steps: int = 0  # steps after which some pad touched
    first_contact_step: int | None = None  # step (1-based) of the first touch; None: never touched
    touch_metric: str = ""  # the task's headline touch-use metric (a key of `metrics`)
    metrics: dict[str, float] = field(default_factory=dict)  # the task's metrics at the last step
    wall_time_s: float = 0.0  # wall-clock duration of the episode


class TaskEpisodeTracker:
    """Tracks the running task episode; ``finish`` logs its outcome, keeps it, and appends it to a JSONL file."""

    def __init__(self, outcomes_path: str | None = None):
        self.outcomes: list[TaskEpisodeOutcome] = []
        self.path = Path(outcomes_path) if outcomes_path else None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self.current: TaskEpisodeOutcome | None = None
        self._t0 = 0.0

    def start(
        self, task: str, episode: int, seed: int, start_step: int, info: dict, touch_metric: str
    ) -> None:
        contact = bool(np.asarray(info["contact"]).any())
        self.current = TaskEpisodeOutcome(
            task=task,
            episode=episode,
            seed=seed,
            start_step=start_step,
            started_in_contact=contact,
            touch_metric=touch_metric,
        )
        self._t0 = time.perf_counter()

    def step(self, info: dict) -> None:
        ep = self.current
        ep.steps += 1
        ep.success = ep.success or bool(info["is_success"])
        if np.asarray(info["contact"]).any():
            ep.contact_steps += 1
            if ep.first_contact_step is None:
                ep.first_contact_step = ep.steps
        ep.failure = str(info.get("failure", "") or "")
        ep.metrics = {
            k: float(v)
            for k, v in info.items()
            if k not in ("is_success", "contact")
            and isinstance(v, int | float | np.number)
            and not isinstance(v, bool)
        }

    def finish(self, end: str) -> TaskEpisodeOutcome:
        ep, self.current = self.current, None
        ep.end = end
        ep.wall_time_s = round(time.perf_counter() - self._t0, 4)
        self.outcomes.append(ep)
        touch = (
            f", {ep.touch_metric}={ep.metrics[ep.touch_metric]:.3f}" if ep.touch_metric in ep.metrics else ""
        )
        logger.info(
            "caat_tactile_sim %s episode %d (seed %d): %s%s after %d steps, contact in %d steps%s",
            ep.task,
            ep.episode,
            ep.seed,
            end,
            f" ({ep.failure})" if ep.failure else "",
            ep.steps,
            ep.contact_steps,
            touch,
        )
        if self.path is not None:
            with self.path.open("a") as f:
                f.write(json.dumps(asdict(ep)) + "\n")
        return ep


def read_outcomes(path: str | Path) -> list[TaskEpisodeOutcome]:
    """The outcomes a robot appended to ``path`` (``--robot.outcomes_path``)."""
    lines = Path(path).read_text().splitlines()
    return [TaskEpisodeOutcome(**json.loads(line)) for line in lines if line.strip()]
