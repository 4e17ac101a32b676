"""A benchmark grid: tasks x methods x demo budgets x training seeds, read from a JSON file.

Each combination is a :class:`Cell`: one ``lerobot-train`` run and its evaluation, written to one JSON file
under ``results_dir`` and never recomputed once written.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from lerobot_caat.envs.constants import TASK_NAMES

# Method name (as in the paper's tables) -> display label and `--policy.*` overrides on the backbone preset.
METHODS: dict[str, tuple[str, dict[str, object]]] = {
    "camera_only": ("Camera + state (no touch)", {"use_tactile": False}),
    "concat_dtm": ("Concat + DTM", {"fusion": "concat", "tactile_masking": True}),
    "gate_dtm": ("Gate + DTM", {"fusion": "gate", "tactile_masking": True}),
    "caat_numerical_dtm": (
        "CAAT (numerical) + DTM",
        {"fusion": "caat", "scaling": "numerical", "tactile_masking": True},
    ),
    "caat_binary_dtm": (
        "CAAT (binary) + DTM",
        {"fusion": "caat", "scaling": "binary", "tactile_masking": True},
    ),
    "caat_learnable_dtm": (
        "CAAT (learnable) + DTM",
        {"fusion": "caat", "scaling": "learnable", "tactile_masking": True},
    ),
    "concat": ("Concat (no DTM)", {"fusion": "concat", "tactile_masking": False}),
    "gate": ("Gate (no DTM)", {"fusion": "gate", "tactile_masking": False}),
    "caat_numerical": (
        "CAAT (numerical, no DTM)",
        {"fusion": "caat", "scaling": "numerical", "tactile_masking": False},
    ),
}

ABLATIONS = ("frozen", "shuffled")


@dataclass
class CollectSpec:
    """One demo collection per task; every smaller budget trains on its first episodes."""

    num_episodes: int = 150  # successful expert episodes collected per task (>= the largest budget)
    seed: int = 0  # attempt i uses env seed seed + i
    max_attempts: int | None = None  # default of lerobot-caat-collect: 3 * num_episodes + 20

    def seed_range(self) -> range:
        """Every env seed the collector may use (its attempt budget)."""
        attempts = self.max_attempts or 3 * self.num_episodes + 20
        return range(self.seed, self.seed + attempts)


@dataclass
class EvalSpec:
    """Evaluation episodes, identical for every method so that methods are compared on paired episodes."""

    n_episodes: int = 200  # episodes per checkpoint
    seed_start: int = 100_000  # env seeds seed_start .. seed_start + n_episodes - 1 (disjoint from demos)
    batch_size: int = 10  # envs stepped together (one policy call for the batch)
    ablations: list[str] = field(default_factory=lambda: list(ABLATIONS))  # tactile policies only
    ablation_episodes: int = 100  # first episodes of the same seeds, on the last checkpoint
    donor_seed_offset: int = 500_000  # shuffled ablation: touch from the expert at seed + offset
    episode_length: int | None = None  # None: the env's (grid.env or the task's default)
    # --policy.* set on each checkpoint's config when it is loaded for evaluation, as `lerobot-eval
    # --policy.path=<ckpt> --policy.<key>=<value>` sets them: inference settings such as ACT's temporal
    # ensembling ({"n_action_steps": 1, "temporal_ensemble_coeff": 0.01}). Training is unchanged, so a grid that
    # only adds these can evaluate another grid's runs (`train_runs_from`).
    policy_overrides: dict[str, object] = field(default_factory=dict)

    def seeds(self, n: int | None = None) -> list[int]:
        return list(range(self.seed_start, self.seed_start + (n or self.n_episodes)))


@dataclass
class GridConfig:
    name: str  # the grid's name (results go to results_dir/<name>)
    policy_config: str  # a lerobot-train preset (JSON) whose "policy" block is the backbone
    tasks: list[str]
    methods: list[str]
    demos: list[int]  # demo budgets (episodes of the task's collection, first N)
    train_seeds: list[int]  # lerobot-train --seed values (torch init and data order)
    policy_overrides: dict[str, object] = field(default_factory=dict)  # --policy.* for every method
    # caat_tactile env options (collection and eval); other values than the defaults collect into a dataset
    # folder of their own (``LiftBottle-v0_cam48x48_150ep_seed0``: ``run.collection_form``).
    env: dict[str, object] = field(default_factory=dict)
    steps: int = 1200
    # Steps for a task whose budget comes from its own learning curve (e.g. {"InsertTube-v0": 1800}); every
    # other task trains `steps`. A task's cells carry its own steps in their settings signature.
    task_steps: dict[str, int] = field(default_factory=dict)
    batch_size: int = 16
    save_freq: int = 300  # checkpoints: the learning curve and the checkpoints ranked over
    rank_checkpoints: int = 2  # success is averaged over the last this many checkpoints
    num_workers: int = 2
    collect: CollectSpec = field(default_factory=CollectSpec)
    eval: EvalSpec = field(default_factory=EvalSpec)
    curve_checkpoints: bool = False  # also evaluate every earlier checkpoint (learning curve)
    results_dir: str = "benchmarks/results"
    work_dir: str = "outputs/bench"  # datasets and training runs (not committed)
    figures_dir: str = "docs/results"  # plots go to figures_dir/<name>/ (needs the viz extra)
    # Names of other grids under results_dir whose cells the report pairs against this grid's (same task,
    # budget and method, shared evaluation seeds): e.g. one setting changed through policy_overrides.
    compare_to: list[str] = field(default_factory=list)
    # Names of other grids under results_dir run with the same settings (the same signature) whose finished
    # cells of this grid's tasks and budgets join its tables and plots, never rerun from here: e.g. the DTM
    # methods of `cpu_main` beside the no-DTM variants of `cpu_lift_variants` (the paper's Table 3). A cell this
    # grid lists that one of them finished with the same settings is done here too: a grid that extends
    # earlier seeds to a planned count lists them all and trains only the missing cells.
    pool_with: list[str] = field(default_factory=list)
    # Names of other grids (same work_dir) whose finished training run of the same cell id this grid
    # evaluates instead of training again, when that run is this cell's run continued: the same
    # lerobot-train command except --steps and --output_dir, at least this cell's steps, every checkpoint this
    # grid evaluates saved, and no learning-rate schedule (so its checkpoint S is the run trained to S).
    # E.g. the learning-curve grid that chose the budget trained the same cells to 2400 steps.
    train_runs_from: list[str] = field(default_factory=list)
    # Names of other grids (same work_dir) whose finished, shorter training run of the same cell id this grid
    # continues to its own steps instead of training from step 0: the same lerobot-train command except
    # --steps and --output_dir, and no learning-rate schedule or one that does not depend on the run's
    # length, so the continued run is the run of this grid's length. Its checkpoints are copied into this
    # cell's run (the other grid's run is left as it was) and `lerobot-train --resume=true` goes on from the
    # last one; the cell records the run in `extended_from`. E.g. a curve to 8000 steps from 4000-step runs.
    extend_runs_from: list[str] = field(default_factory=list)

    @classmethod
    def from_json(cls, path: str | Path) -> GridConfig:
        raw = json.loads(Path(path).read_text())
        if not isinstance(raw, dict):
            raise ValueError(f"{path}: expected a JSON object with the grid's fields.")
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(raw) - known)
        if unknown:
            raise ValueError(f"{path}: unknown grid key(s) {unknown}; valid keys: {sorted(known)}.")
        collect = CollectSpec(**raw.pop("collect", {}))
        eval_spec = EvalSpec(**raw.pop("eval", {}))
        cfg = cls(**raw, collect=collect, eval=eval_spec)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        for task in self.tasks:
            if task not in TASK_NAMES:
                raise ValueError(f"grid.tasks: unknown task {task!r}; valid: {list(TASK_NAMES)}.")
        for method in self.methods:
            if method not in METHODS:
                raise ValueError(f"grid.methods: unknown method {method!r}; valid: {list(METHODS)}.")
        if not self.demos or min(self.demos) < 1 or max(self.demos) > self.collect.num_episodes:
            raise ValueError(
                f"grid.demos={self.demos}: every budget must be in [1, collect.num_episodes="
                f"{self.collect.num_episodes}] (smaller budgets are subsets of one collection)."
            )
        for key in ("compare_to", "pool_with", "train_runs_from", "extend_runs_from"):
            if self.name in getattr(self, key):
                raise ValueError(f"grid.{key} names this grid itself ({self.name!r}).")
        if not self.train_seeds:
            raise ValueError("grid.train_seeds: expected at least one seed.")
        for ab in self.eval.ablations:
            if ab not in ABLATIONS:
                raise ValueError(f"grid.eval.ablations: unknown ablation {ab!r}; valid: {list(ABLATIONS)}.")
        if not 1 <= self.eval.ablation_episodes <= self.eval.n_episodes:
            raise ValueError("grid.eval.ablation_episodes must be in [1, eval.n_episodes].")
        self._check_eval_overrides()
        for task in self.task_steps:
            if task not in self.tasks:
                raise ValueError(f"grid.task_steps: {task!r} is not one of grid.tasks {self.tasks}.")
        for key, steps in (
            ("steps", self.steps),
            *((f"task_steps[{t!r}]", s) for t, s in self.task_steps.items()),
        ):
            if not isinstance(steps, int) or steps < 1:
                raise ValueError(f"grid.{key}={steps!r}: expected a positive number of training steps.")
            if self.save_freq < 1 or steps % self.save_freq:
                raise ValueError(f"grid.save_freq={self.save_freq} must divide grid.{key}={steps}.")
            if not 1 <= self.rank_checkpoints <= steps // self.save_freq:
                raise ValueError(
                    f"grid.rank_checkpoints={self.rank_checkpoints}: expected 1..{steps // self.save_freq} "
                    f"(the number of checkpoints grid.{key} saves)."
                )
        from lerobot_caat.envs.configuration_caat_tactile import CaatTactileEnvConfig

        valid_env = set(CaatTactileEnvConfig.__dataclass_fields__) - {"task", "features", "features_map"}
        bad_env = sorted(set(self.env) - valid_env)
        if bad_env:
            raise ValueError(
                f"grid.env: unknown caat_tactile option(s) {bad_env}; valid: {sorted(valid_env)}."
            )
        self._check_references()
        clash = sorted(set(self.policy_overrides) & {k for m in self.methods for k in METHODS[m][1]})
        if clash:
            raise ValueError(f"grid.policy_overrides sets {clash}, which the methods define; remove them.")
        demo_seeds = self.collect.seed_range()
        for seeds, what in (
            (self.eval.seeds(), "eval seeds"),
            (
                range(
                    self.eval.seed_start + self.eval.donor_seed_offset,
                    self.eval.seed_start + self.eval.donor_seed_offset + self.eval.n_episodes,
                ),
                "shuffled-ablation donor seeds",
            ),
        ):
            overlap = set(seeds) & set(demo_seeds)
            if overlap:
                raise ValueError(
                    f"grid: {what} overlap the demo collection's env seeds "
                    f"({demo_seeds.start}..{demo_seeds.stop - 1}) at {sorted(overlap)[:5]}...; move "
                    "eval.seed_start so that evaluation never sees a training episode."
                )

    def _check_eval_overrides(self) -> None:
        """Evaluation overrides must be fields of the preset's policy type (a typo would otherwise be found
        only after training, when the first checkpoint is loaded)."""
        if not self.eval.policy_overrides:
            return
        from lerobot.configs.policies import PreTrainedConfig

        import lerobot_caat  # noqa: F401  (registers the policy types)

        policy_type = json.loads(Path(self.policy_config).read_text()).get("policy", {}).get("type")
        fields = set(PreTrainedConfig.get_choice_class(policy_type).__dataclass_fields__)
        unknown = sorted(set(self.eval.policy_overrides) - fields)
        if unknown:
            raise ValueError(
                f"grid.eval.policy_overrides: {unknown} are not fields of the {policy_type!r} policy config "
                f"({self.policy_config}); e.g. n_action_steps, temporal_ensemble_coeff."
            )

    def _check_references(self) -> None:
        """A task that starts in contact has a touched first frame: the default first-frame reference would
        make Dynamic Tactile Masking mask all touch. Such a grid must choose its reference explicitly."""
        from lerobot_caat.envs.tasks import TASKS

        in_contact = [
            t for t in self.tasks if self.env.get("contact_at_start", TASKS[t].default_contact_at_start)
        ]
        uses_touch = any(METHODS[m][1].get("use_tactile", True) is not False for m in self.methods)
        if in_contact and uses_touch and "reference_mode" not in self.policy_overrides:
            raise ValueError(
                f"grid.tasks {in_contact} start in contact, so the default reference_mode='first_frame' is a "
                "touched frame and Dynamic Tactile Masking would mask all touch. Set grid.policy_overrides "
                '{"reference_mode": "image"} (each task\'s collected no-contact images, filled in per task), '
                'or {"reference_mode": "first_frame"} explicitly, or grid.env {"contact_at_start": false}.'
            )

    def env_config(self, task: str, evaluation: bool = False):
        from lerobot_caat.envs.configuration_caat_tactile import CaatTactileEnvConfig

        options = dict(self.env)
        if evaluation and self.eval.episode_length is not None:
            options["episode_length"] = self.eval.episode_length
        return CaatTactileEnvConfig(task=task, **options)

    def steps_for(self, task: str) -> int:
        return self.task_steps.get(task, self.steps)

    def checkpoint_steps(self, task: str) -> list[int]:
        return list(range(self.save_freq, self.steps_for(task) + 1, self.save_freq))

    def cells(self) -> list[Cell]:
        return [
            Cell(task, method, demos, seed)
            for task in self.tasks
            for demos in sorted(self.demos, reverse=True)
            for seed in self.train_seeds
            for method in self.methods
        ]

    def training_signature(self, task: str) -> dict:
        """What a cell of ``task`` depends on besides its own coordinates (stored in each cell's JSON)."""
        preset = json.loads(Path(self.policy_config).read_text())
        return {
            "policy_preset": preset.get("policy", {}),
            "policy_config": self.policy_config,
            "policy_overrides": self.policy_overrides,
            "env": self.env,
            "steps": self.steps_for(task),
            "batch_size": self.batch_size,
            "save_freq": self.save_freq,
            "rank_checkpoints": self.rank_checkpoints,
            "collect": asdict(self.collect),
            "eval": self._eval_signature(),
        }

    def _eval_signature(self) -> dict:
        # Without evaluation overrides the signature is the one earlier grids' cells recorded.
        spec = asdict(self.eval)
        if not spec["policy_overrides"]:
            del spec["policy_overrides"]
        return spec

    def signature_hash(self, task: str) -> str:
        text = json.dumps(self.training_signature(task), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    def signatures(self) -> dict[str, str]:
        """The settings signature of each task's cells (they differ only where `task_steps` sets a task)."""
        return {task: self.signature_hash(task) for task in self.tasks}


@dataclass(frozen=True)
class Cell:
    task: str
    method: str
    demos: int
    seed: int

    @property
    def cell_id(self) -> str:
        return f"{self.task}__{self.method}__{self.demos}demos__seed{self.seed}"

    @property
    def uses_tactile(self) -> bool:
        return METHODS[self.method][1].get("use_tactile", True) is not False
