"""Fill a benchmark grid cell by cell, resumably (``python benchmarks/run_grid.py``, from the repo root).

    python benchmarks/run_grid.py --config=benchmarks/grids/pilot.json            # run what is missing
    python benchmarks/run_grid.py --config=benchmarks/grids/pilot.json --dry_run  # cells and their state
    python benchmarks/run_grid.py --config=benchmarks/grids/pilot.json --launcher=slurm --slurm_partition=gpu
    python benchmarks/run_grid.py --config=benchmarks/grids/pilot.json --report   # tables and plots only

A cell (task, method, demo budget, training seed) is: the task's demo collection (``lerobot-caat-collect``,
once per task; a budget of N trains on its first N episodes via ``--dataset.episodes``), one ``lerobot-train``
run, and the evaluation of its last ``rank_checkpoints`` checkpoints on the grid's evaluation seeds (plus
the tactile ablations on the last checkpoint). Its result is one JSON file,
``<results_dir>/<name>/cells/<cell_id>.json``, written atomically when the cell is complete and never
recomputed: delete the file to redo a cell. An interrupted training run resumes from its last checkpoint
(``lerobot-train --resume=true``). A cell whose run another grid already trained further (``train_runs_from``:
the same command except its length, no learning-rate schedule or one that does not depend on the run's
length) evaluates that run's checkpoints instead of training again; one whose run another grid trained
less far (``extend_runs_from``, the same conditions) continues that run from its last checkpoint; and a cell
that a ``pool_with`` grid finished with the same settings is done here too (a grid extending earlier seeds
lists them all). Cells are
independent jobs: they run in sequence here by default, or are submitted through submitit
(``--launcher=slurm``; ``--launcher=debug`` runs them through submitit's in-process executor, which is what
the tests use).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path

from tqdm import tqdm

from harness.grid import METHODS, Cell, GridConfig
from lerobot_caat.cli_args import cli_flags
from lerobot_caat.envs.constants import TACTILE_SENSORS

CELL_FORMAT = 1
# Written into a cell's training run when it continues another grid's shorter run (`extend_runs_from`).
EXTENDED_FROM = "extended_from.json"


# What the harness itself writes into a checkout (tables, cell JSONs, plots): not a code change.
GENERATED_PATHS = ("benchmarks/results", "docs/results")


def _git_commit(cwd: Path = Path(__file__).parent) -> str:
    """HEAD of the checkout the code runs from, with "-dirty" when tracked files other than the harness's
    own generated results differ from it."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=cwd
        )
        dirty = subprocess.run(
            [
                "git",
                "status",
                "--porcelain",
                "--untracked-files=no",
                "--",
                ":(top)",
                *(f":(top,exclude){path}" for path in GENERATED_PATHS),
            ],
            capture_output=True,
            text=True,
            cwd=cwd,
        ).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _cpuinfo_field(name: str, cpuinfo: str) -> str | None:
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == name:
            return value.strip()
    return None


def _read_cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def cpu_model(cpuinfo: str | None = None) -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what ``platform`` knows. MuJoCo's floating point
    follows the CPU, so the same seeded rollout can differ by a step between machines: a grid records it."""
    cpuinfo = _read_cpuinfo() if cpuinfo is None else cpuinfo
    return _cpuinfo_field("model name", cpuinfo) or platform.processor() or platform.machine()


def cpu_generation(cpuinfo: str | None = None) -> str | None:
    """E.g. ``"family 26 model 2"``: what tells two CPUs of one model name apart. Hypervisors may report a bare
    "AMD EPYC" for several generations whose arithmetic differs (a seeded collection differs by a few frames
    between them: docs/results.md, "Limits"). None where /proc/cpuinfo does not say."""
    cpuinfo = _read_cpuinfo() if cpuinfo is None else cpuinfo
    family, model = _cpuinfo_field("cpu family", cpuinfo), _cpuinfo_field("model", cpuinfo)
    return f"family {family} model {model}" if family and model else None


def cpu_label(cpuinfo: str | None = None) -> str:
    """E.g. ``"AMD EPYC (family 26 model 2)"``: the CPU as the timing scripts' headers name it, so that a
    table from one of two same-named generations says which."""
    cpuinfo = _read_cpuinfo() if cpuinfo is None else cpuinfo
    name, generation = cpu_model(cpuinfo), cpu_generation(cpuinfo)
    return f"{name} ({generation})" if generation else name


def _version(package: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(package)
    except PackageNotFoundError:
        return None


def machine_description() -> dict:
    import torch

    return {
        "hostname": platform.node(),
        "processor": platform.processor() or platform.machine(),
        "cpu_model": cpu_model(),
        "cpu_generation": cpu_generation(),
        "mujoco": _version("mujoco"),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "python": platform.python_version(),
        "torch": torch.__version__,
    }


def _write_json_atomic(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def _bin(name: str) -> str:
    """A console script of this environment (next to the running interpreter), else from PATH."""
    local = Path(sys.executable).parent / name
    return str(local) if local.exists() else name


def _run(cmd: list[str], log: Path) -> None:
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as fh:
        fh.write(f"\n+ {' '.join(cmd)}\n")
        fh.flush()
        proc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT)
    if proc.returncode:
        raise RuntimeError(f"command failed (exit {proc.returncode}), see {log}: {' '.join(cmd)}")


def check_free_space(folder: Path, min_free_gb: float) -> None:
    """Refuse to start a cell that would die mid-run on a full disk (a checkpoint write fails, the run is lost).

    A cell keeps every saved checkpoint (learning curves and checkpoint averages evaluate them), five a cell,
    each with the weights and the optimizer state (more with ``ema_decay``).
    """
    folder.mkdir(parents=True, exist_ok=True)
    free_gb = shutil.disk_usage(folder).free / 1e9
    if free_gb < min_free_gb:
        raise RuntimeError(
            f"only {free_gb:.1f} GB free under the grid's work_dir {folder} (--min_free_gb={min_free_gb:g}): "
            "free some space (finished cells' checkpoints/*/training_state are only needed to resume) "
            "or lower --min_free_gb"
        )


def collection_form(env: dict[str, object]) -> str:
    """The dataset-name suffix of the grid.env options that change what is collected ('' for the defaults).

    Another camera size, tactile form or sensor setting is another dataset (the collector refuses to mix
    settings at one root), so each gets its own folder: ``_taxels``, ``_cam48x48``, ``_tac32x32``, and
    ``_<option>-<value>`` for any other option that differs from its default. Options that change only
    ``render()`` (eval videos) are left out, as the collector leaves them out of its record.
    """
    from lerobot_caat.envs.configuration_caat_tactile import CaatTactileEnvConfig

    defaults = {k: f.default for k, f in CaatTactileEnvConfig.__dataclass_fields__.items()}
    changed = {k: v for k, v in env.items() if k != "render_tactile" and v != defaults.get(k)}
    parts = []
    if "tactile_format" in changed:
        parts.append(str(changed.pop("tactile_format")))
    for prefix, (h, w) in {
        "cam": ("observation_height", "observation_width"),
        "tac": ("tactile_height", "tactile_width"),
    }.items():
        if h in changed or w in changed:
            changed.pop(h, None)
            changed.pop(w, None)
            parts.append(f"{prefix}{env.get(h, defaults[h])}x{env.get(w, defaults[w])}")
    parts += [f"{k}-{changed[k]}" for k in sorted(changed)]
    return "".join(f"_{p}" for p in parts)


class GridRunner:
    def __init__(self, grid: GridConfig, min_free_gb: float = 0.0):
        self.grid = grid
        self.min_free_gb = min_free_gb
        self.results = Path(grid.results_dir) / grid.name
        self.work = Path(grid.work_dir)
        self.figures = Path(grid.figures_dir) / grid.name
        # The code this process runs: taken at start, since the checkout may move on during a long grid.
        self.commit = _git_commit()

    def report(self) -> str:
        """Regenerate the grid's tables and plots (paired against the grids it names in ``compare_to``)."""
        from harness.report import write_report

        others = [Path(self.grid.results_dir) / name for name in self.grid.compare_to]
        pooled = [Path(self.grid.results_dir) / name for name in self.grid.pool_with]
        return write_report(
            self.results,
            self.figures,
            compare_to=others,
            pool_with=pooled,
            signatures=self.grid.signatures(),
        )

    # ------------------------------------------------------------------ paths
    def cell_path(self, cell: Cell) -> Path:
        return self.results / "cells" / f"{cell.cell_id}.json"

    def pooled_path(self, cell: Cell) -> Path | None:
        """The cell's JSON in one of ``pool_with``'s grids, finished there with this grid's settings for its
        task (the same signature): the same cell, which the report pools and the runner does not train again.
        A same-named cell with other settings is not it (None)."""
        signature = self.grid.signature_hash(cell.task)
        for name in self.grid.pool_with:
            path = Path(self.grid.results_dir) / name / "cells" / f"{cell.cell_id}.json"
            if path.exists() and json.loads(path.read_text()).get("signature") == signature:
                return path
        return None

    def done_path(self, cell: Cell) -> Path | None:
        """Where the cell's finished JSON is (this grid's, else a pooled grid's); None while it is to run."""
        own = self.cell_path(cell)
        return own if own.exists() else self.pooled_path(cell)

    def _dataset_name(self, task: str) -> str:
        c = self.grid.collect
        return f"{task}{collection_form(self.grid.env)}_{c.num_episodes}ep_seed{c.seed}"

    def dataset_root(self, task: str) -> Path:
        return self.work / "data" / self._dataset_name(task)

    def dataset_repo_id(self, task: str) -> str:
        return f"local/{self._dataset_name(task).lower()}"

    def train_dir(self, cell: Cell) -> Path:
        return self.work / "train" / self.grid.name / cell.cell_id

    # ------------------------------------------------------------------ stages
    def collection_is_complete(self, task: str) -> bool:
        """True when the task's collection exists with this grid's settings, by the collector's own rule (which
        refuses a different dataset at that root): then no collector process is started for the cell."""
        from lerobot_caat.envs.collection import (
            CollectConfig,
            CollectDatasetConfig,
            existing_dataset_is_complete,
        )
        from lerobot_caat.envs.configuration_caat_tactile import CaatTactileEnvConfig

        c = self.grid.collect
        cfg = CollectConfig(
            env=CaatTactileEnvConfig(task=task, **self.grid.env),
            dataset=CollectDatasetConfig(
                repo_id=self.dataset_repo_id(task), root=str(self.dataset_root(task))
            ),
            num_episodes=c.num_episodes,
            seed=c.seed,
            max_attempts=c.max_attempts,
        )
        return existing_dataset_is_complete(cfg, self.dataset_root(task))

    def collect(self, task: str, log: Path) -> float:
        """Collect the task's demos (a finished collection with the same settings is reused)."""
        start = time.perf_counter()
        c = self.grid.collect
        root = self.dataset_root(task)
        if self.collection_is_complete(task):
            return time.perf_counter() - start
        existed = (root / "meta" / "caat_collect.json").exists()
        cmd = [
            _bin("lerobot-caat-collect"),
            f"--env.task={task}",
            f"--num_episodes={c.num_episodes}",
            f"--seed={c.seed}",
            f"--dataset.repo_id={self.dataset_repo_id(task)}",
            f"--dataset.root={self.dataset_root(task)}",
            *cli_flags("env", self.grid.env),
        ]
        if c.max_attempts is not None:
            cmd.append(f"--max_attempts={c.max_attempts}")
        _run(cmd, log)
        seconds = time.perf_counter() - start
        if not existed:  # a real collection: keep its cost for the performance table
            info = json.loads((root / "meta" / "info.json").read_text())
            _write_json_atomic(
                self.results / "collections" / f"{root.name}.json",
                {
                    "task": task,
                    "seconds": seconds,
                    "episodes": info["total_episodes"],
                    "frames": info["total_frames"],
                    "command": cmd,
                    "machine": machine_description(),
                    "date": datetime.now(UTC).isoformat(timespec="seconds"),
                    "git_commit": self.commit,
                },
            )
        return seconds

    def train_command(self, cell: Cell) -> list[str]:
        """The ``lerobot-train`` command of a cell from scratch (what its JSON records)."""
        g = self.grid
        out = self.train_dir(cell)
        settings = {**g.policy_overrides, **METHODS[cell.method][1]}
        if settings.get("reference_mode") == "image" and "reference_images" not in settings:
            # The no-contact image per sensor that lerobot-caat-collect stores with the task's collection
            # (.npy baselines in the taxel form), for the sensors the policy reads.
            folder = self.dataset_root(cell.task) / "meta" / "tactile_reference"
            sensors = [k.rsplit(".", 1)[-1] for k in settings.get("tactile_keys") or TACTILE_SENSORS]
            ext = "png" if self.grid.env.get("tactile_format", "rgb") == "rgb" else "npy"
            settings["reference_images"] = [str(folder / f"{sensor}.{ext}") for sensor in sensors]
        overrides = cli_flags("policy", settings)
        episodes = ",".join(str(i) for i in range(cell.demos))
        return [
            _bin("lerobot-train"),
            f"--config_path={g.policy_config}",
            f"--dataset.repo_id={self.dataset_repo_id(cell.task)}",
            f"--dataset.root={self.dataset_root(cell.task)}",
            f"--dataset.episodes=[{episodes}]",
            *overrides,
            f"--seed={cell.seed}",
            f"--steps={g.steps_for(cell.task)}",
            f"--batch_size={g.batch_size}",
            f"--save_freq={g.save_freq}",
            f"--log_freq={max(1, g.save_freq // 3)}",
            f"--num_workers={g.num_workers}",
            f"--output_dir={out}",
            "--policy.push_to_hub=false",
            "--wandb.enable=false",
        ]

    def _same_cell_runs(self, cell: Cell, grids: list[str]):
        """(grid, run folder, train command) of each of ``grids``' finished cells with this cell's id whose
        lerobot-train command is this cell's except for its length and output folder."""
        own = _without_run_length(self.train_command(cell))
        for name in grids:
            record = Path(self.grid.results_dir) / name / "cells" / f"{cell.cell_id}.json"
            if not record.exists():
                continue
            command = json.loads(record.read_text())["train_command"]
            if _without_run_length(command) == own:
                yield name, self.work / "train" / name / cell.cell_id, command

    def reusable_run(self, cell: Cell) -> dict | None:
        """The finished training run of the same cell in one of ``train_runs_from``'s grids that is this
        cell's run continued (see the field), as ``{"grid", "train_dir", "train_command"}``; else None."""
        for name, run, command in self._same_cell_runs(cell, self.grid.train_runs_from):
            checkpoints = [
                run / "checkpoints" / f"{s:06d}" / "pretrained_model" for s in self._to_evaluate(cell)
            ]
            if not all(c.exists() for c in checkpoints):
                continue
            trained = json.loads((checkpoints[-1] / "train_config.json").read_text())
            if trained["steps"] < self.grid.steps_for(cell.task) or not schedule_is_length_free(
                trained.get("scheduler")
            ):
                continue  # a schedule that depends on the run's length: its checkpoint S is not a run to S
            return {"grid": name, "train_dir": str(run), "train_command": command}
        return None

    def extendable_run(self, cell: Cell) -> dict | None:
        """The finished, shorter training run of the same cell in one of ``extend_runs_from``'s grids that this
        cell's run continues (see the field), as ``{"grid", "train_dir", "train_command", "steps"}``; else None."""
        for name, run, command in self._same_cell_runs(cell, self.grid.extend_runs_from):
            last = run / "checkpoints" / "last"
            config = last / "pretrained_model" / "train_config.json"
            if not config.exists():
                continue
            trained = json.loads(config.read_text())
            if (
                last.resolve().name != f"{trained['steps']:06d}"  # its own run is not finished
                or trained["steps"] >= self.grid.steps_for(cell.task)
                or not schedule_is_length_free(trained.get("scheduler"))
            ):
                continue
            return {"grid": name, "train_dir": str(run), "train_command": command, "steps": trained["steps"]}
        return None

    def own_run_step(self, cell: Cell) -> int | None:
        """The step of the last checkpoint of the cell's own training run (None before its first one)."""
        last = self.train_dir(cell) / "checkpoints" / "last"
        return int(last.resolve().name) if last.exists() else None

    def extended_from(self, cell: Cell) -> dict | None:
        """The run the cell's own run continues (``extendable_run``'s record when it was copied), else None."""
        marker = self.train_dir(cell) / EXTENDED_FROM
        return json.loads(marker.read_text()) if marker.exists() else None

    def run_dir(self, cell: Cell) -> Path:
        """Where the cell's checkpoints are: its own training run or the reused one."""
        reused = self.reusable_run(cell)
        return Path(reused["train_dir"]) if reused else self.train_dir(cell)

    def _ranked(self, cell: Cell) -> list[int]:
        return self.grid.checkpoint_steps(cell.task)[-self.grid.rank_checkpoints :]

    def _to_evaluate(self, cell: Cell) -> list[int]:
        return self.grid.checkpoint_steps(cell.task) if self.grid.curve_checkpoints else self._ranked(cell)

    def train(self, cell: Cell, log: Path) -> tuple[float, bool]:
        """Train (or finish training) the cell; wall seconds of this call and whether it resumed a run."""
        start = time.perf_counter()
        out = self.train_dir(cell)
        final = out / "checkpoints" / f"{self.grid.steps_for(cell.task):06d}"
        last = out / "checkpoints" / "last"
        # Finished only if `last` points at the final step: lerobot-train moves `last` after a checkpoint is
        # completely written, so a final checkpoint cut short (a full disk, a kill) is trained again.
        if final.exists() and last.exists() and last.resolve() == final.resolve():
            return 0.0, True
        if out.exists() and not last.exists():  # started but never checkpointed: start over
            shutil.rmtree(out)
        if not out.exists() and (source := self.extendable_run(cell)):
            # Continue another grid's shorter run of this cell from a copy of its checkpoints (its own run and
            # cell stay as they were), put in place whole; the record says where the first steps were trained.
            partial = out.with_name(f"{out.name}.partial")
            shutil.rmtree(partial, ignore_errors=True)
            shutil.copytree(Path(source["train_dir"]) / "checkpoints", partial / "checkpoints", symlinks=True)
            _write_json_atomic(partial / EXTENDED_FROM, source)
            partial.rename(out)
        if last.exists():  # interrupted (or extended): continue from the last checkpoint
            config = last / "pretrained_model" / "train_config.json"
            # --steps and --output_dir: an extended run's copied checkpoints still name the shorter run's.
            resume = [f"--steps={self.grid.steps_for(cell.task)}", f"--output_dir={out}"]
            _run([_bin("lerobot-train"), f"--config_path={config}", "--resume=true", *resume], log)
            return time.perf_counter() - start, True
        _run(self.train_command(cell), log)
        return time.perf_counter() - start, False

    def evaluate(self, cell: Cell, progress: bool = True) -> dict:
        from harness.evaluate import evaluate, load_policy

        g, e = self.grid, self.grid.eval
        env_cfg = g.env_config(cell.task, evaluation=True)
        ranked, to_eval, run = self._ranked(cell), self._to_evaluate(cell), self.run_dir(cell)
        ablations = e.ablations if cell.uses_tactile else []
        total = len(to_eval) * e.n_episodes + len(ablations) * e.ablation_episodes
        bar = tqdm(total=total, desc=f"eval {cell.cell_id}", unit="ep", disable=not progress)
        checkpoints, ablation_results = {}, {}
        try:
            for step in to_eval:
                path = run / "checkpoints" / f"{step:06d}" / "pretrained_model"
                loaded = load_policy(path, env_cfg, overrides=e.policy_overrides)
                episodes, secs = evaluate(loaded, env_cfg, e.seeds(), e.batch_size, progress=bar)
                checkpoints[str(step)] = {"episodes": [asdict(x) for x in episodes], "seconds": secs}
            for ab in ablations:
                seeds = e.seeds(e.ablation_episodes)
                episodes, secs = evaluate(
                    loaded,
                    env_cfg,
                    seeds,
                    e.batch_size,
                    ablation=ab,
                    donor_seed_offset=e.donor_seed_offset,
                    progress=bar,
                )
                ablation_results[ab] = {
                    "checkpoint": str(to_eval[-1]),
                    "episodes": [asdict(x) for x in episodes],
                    "seconds": secs,
                }
        finally:
            bar.close()
        return {
            "ranked_checkpoints": [str(s) for s in ranked],
            "checkpoints": checkpoints,
            "ablations": ablation_results,
        }

    def add_curve(self, cell: Cell, progress: bool = True) -> bool:
        """Evaluate a finished cell's other checkpoints too (the learning curve); False if nothing to add.

        Appends to the cell's ``checkpoints`` (same seeds); the ranked checkpoints and ablations stay as they
        were, so the cell's ranked result does not change.
        """
        from harness.evaluate import evaluate, load_policy

        path = self.cell_path(cell)
        data = json.loads(path.read_text())
        missing = [s for s in self.grid.checkpoint_steps(cell.task) if str(s) not in data["checkpoints"]]
        if not missing:
            return False
        e = self.grid.eval
        env_cfg = self.grid.env_config(cell.task, evaluation=True)
        with tqdm(
            total=len(missing) * e.n_episodes, desc=f"curve {cell.cell_id}", unit="ep", disable=not progress
        ) as bar:
            run = self.run_dir(cell)
            for step in missing:
                ckpt = run / "checkpoints" / f"{step:06d}" / "pretrained_model"
                episodes, secs = evaluate(
                    load_policy(ckpt, env_cfg, overrides=e.policy_overrides),
                    env_cfg,
                    e.seeds(),
                    e.batch_size,
                    progress=bar,
                )
                data["checkpoints"][str(step)] = {
                    "episodes": [asdict(x) for x in episodes],
                    "seconds": secs,
                    "added_by": self.commit,
                }
        data["checkpoints"] = dict(sorted(data["checkpoints"].items(), key=lambda kv: int(kv[0])))
        _write_json_atomic(path, data)
        return True

    # ------------------------------------------------------------------ one cell
    def run_cell(self, cell: Cell, progress: bool = True) -> Path:
        """Run one cell unless it is done (here or in a ``pool_with`` grid); returns its JSON's path."""
        done = self.done_path(cell)
        if done is not None:
            return done
        path = self.cell_path(cell)
        check_free_space(self.work, self.min_free_gb)
        log = self.train_dir(cell).with_suffix(".log")
        started = datetime.now(UTC).isoformat(timespec="seconds")
        timings = {"collect_s": self.collect(cell.task, log)}
        reused = self.reusable_run(cell)
        if reused:  # evaluated from another grid's run of the same cell (`train_runs_from`)
            timings["train_s"], resumed = 0.0, False
        else:
            timings["train_s"], resumed = self.train(cell, log)
        extended = None if reused else self.extended_from(cell)
        t0 = time.perf_counter()
        evaluation = self.evaluate(cell, progress=progress)
        timings["eval_s"] = time.perf_counter() - t0
        result = {
            "format": CELL_FORMAT,
            "cell": asdict(cell),
            "cell_id": cell.cell_id,
            "method_label": METHODS[cell.method][0],
            "method_overrides": METHODS[cell.method][1],
            "grid": self.grid.name,
            "signature": self.grid.signature_hash(cell.task),
            "config": self.grid.training_signature(cell.task),
            "train_command": self.train_command(cell),
            **({"trained_by": reused} if reused else {}),
            **({"extended_from": extended} if extended else {}),
            "git_commit": self.commit,
            "machine": machine_description(),
            "started": started,
            "finished": datetime.now(UTC).isoformat(timespec="seconds"),
            "timings": timings,
            "train_resumed": resumed,  # train_s then covers only the part trained in this attempt
            "train_log_tail": _train_metrics(
                Path(reused["train_dir"]).with_suffix(".log") if reused else log
            ),
            **evaluation,
        }
        _write_json_atomic(path, result)
        return path


# diffusers' schedules (LeRobot's `DiffuserSchedulerConfig` passes `name` to `diffusers.get_scheduler`) whose
# rate at step s ignores `num_training_steps`: a longer run's checkpoint at S is what a run of S steps saves.
LENGTH_FREE_DIFFUSER_SCHEDULES = ("constant", "constant_with_warmup")


def schedule_is_length_free(scheduler: dict | None) -> bool:
    """Whether a checkpoint's ``train_config.json`` ``scheduler`` gives the same rates however long the run:
    none (ACT's presets) or a diffusers constant schedule, with or without warm-up."""
    if scheduler is None:
        return True
    return scheduler.get("type") == "diffuser" and scheduler.get("name") in LENGTH_FREE_DIFFUSER_SCHEDULES


def _without_run_length(command: list[str]) -> list[str]:
    """A lerobot-train command without the flags that only say how long it ran and where it wrote, sorted
    (grids may list the same policy overrides in another order)."""
    return sorted(a for a in command if not a.startswith(("--steps=", "--output_dir=")))


def _train_metrics(log: Path) -> list[str]:
    """The last training log lines with step metrics (loss, contact accuracy, keep ratio)."""
    if not log.exists():
        return []
    lines = [ln.split("ot_train.py:")[-1].strip() for ln in log.read_text().splitlines() if " step:" in ln]
    return [ln[ln.find("step:") :] for ln in lines[-3:]]


def _run_cell_job(grid_path: str, cell: Cell, min_free_gb: float) -> str:
    """A picklable job for submitit: rebuild the grid from its file and run one cell."""
    return str(GridRunner(GridConfig.from_json(grid_path), min_free_gb).run_cell(cell, progress=False))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="run_grid.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--config", required=True, help="grid JSON, e.g. benchmarks/grids/pilot.json")
    ap.add_argument(
        "--launcher",
        default="local",
        choices=["local", "debug", "slurm"],
        help="local: in sequence in this process; debug: submitit's in-process executor; "
        "slurm: one submitit job per cell",
    )
    ap.add_argument("--slurm_partition", default=None)
    ap.add_argument("--slurm_timeout_min", type=int, default=120)
    ap.add_argument("--only", nargs="*", default=None, help="run only cells whose id contains one of these")
    ap.add_argument("--max_cells", type=int, default=None, help="stop after running this many cells")
    ap.add_argument(
        "--min_free_gb",
        type=float,
        default=5.0,
        help="refuse to train a cell with less free disk than this under the grid's work_dir",
    )
    ap.add_argument("--dry_run", action="store_true", help="list the cells and which are done")
    ap.add_argument("--report", action="store_true", help="only regenerate tables and plots")
    ap.add_argument(
        "--curve",
        action="store_true",
        help="evaluate the other checkpoints of finished cells (learning curve), then report",
    )
    args = ap.parse_args(argv)

    grid = GridConfig.from_json(args.config)
    runner = GridRunner(grid, args.min_free_gb)
    if args.report:
        print(runner.report())
        return
    cells = grid.cells()
    if args.only:
        cells = [c for c in cells if any(s in c.cell_id for s in args.only)]
    if args.curve:
        for cell in tqdm([c for c in cells if runner.cell_path(c).exists()], desc="curves", unit="cell"):
            runner.add_curve(cell)
        print(runner.report())
        return
    todo = [c for c in cells if runner.done_path(c) is None]
    if args.dry_run:
        for c in cells:
            done = runner.done_path(c)
            reused = None if done else runner.reusable_run(c)
            at = None if done or reused else runner.own_run_step(c)
            source = runner.extended_from(c) if at else None
            extended = None if done or reused or at else runner.extendable_run(c)
            pooled = done is not None and done != runner.cell_path(c)
            print(
                ("done  " if done else "todo  ")
                + c.cell_id
                + (f"  (evaluates grid {reused['grid']}'s training run)" if reused else "")
                + (f"  (its run is at step {at}" if at else "")
                + (f", continued from grid {source['grid']}'s step {source['steps']}" if source else "")
                + (")" if at else "")
                + (
                    f"  (continues grid {extended['grid']}'s run from step {extended['steps']})"
                    if extended
                    else ""
                )
                + (f"  (finished in grid {done.parent.parent.name}, pooled)" if pooled else "")
            )
        print(f"{len(cells) - len(todo)} of {len(cells)} cells done")
        return
    if args.max_cells is not None:
        todo = todo[: args.max_cells]
    if args.launcher == "local":
        with tqdm(total=len(todo), desc=f"grid {grid.name}", unit="cell") as bar:
            for cell in todo:
                bar.set_postfix_str(cell.cell_id)
                runner.run_cell(cell)
                bar.update()
    else:
        import submitit

        # The jobs unpickle `harness.run` in a fresh interpreter (slurm: on another node, with this environment).
        benchmarks_dir = str(Path(__file__).resolve().parents[1])
        os.environ["PYTHONPATH"] = os.pathsep.join(
            filter(None, [benchmarks_dir, os.environ.get("PYTHONPATH")])
        )
        folder = Path(grid.work_dir) / "submitit" / grid.name
        executor = submitit.AutoExecutor(folder=folder, cluster="debug" if args.launcher == "debug" else None)
        if args.launcher == "slurm":
            executor.update_parameters(
                slurm_partition=args.slurm_partition,
                timeout_min=args.slurm_timeout_min,
                cpus_per_task=8,
                gpus_per_node=1,
                name=f"caat-{grid.name}",
            )
        jobs = [
            executor.submit(_run_cell_job, str(Path(args.config).resolve()), c, args.min_free_gb)
            for c in todo
        ]
        for job in tqdm(jobs, desc=f"grid {grid.name}", unit="cell"):
            job.result()
    print(runner.report())


if __name__ == "__main__":
    main()
