"""Scripted-expert demonstrations of a caat_tactile task, collected into a LeRobotDataset (v3): the library
behind ``lerobot-caat-collect`` (:mod:`lerobot_caat.scripts.collect`, its command line).

Only successful episodes are kept (the number discarded is reported). Episode attempt ``i`` uses env seed
``seed + i``; the kept episodes are the first ``num_episodes`` successful attempts in attempt order, so the
dataset does not depend on the number of workers.

Crash safety / resume: every finished attempt is first written atomically to a staging folder next to the
dataset (``<root>.staging``). The LeRobotDataset is only built once enough successes are staged, so an
interrupted run (Ctrl-C, kill, power loss) never leaves a half-written dataset: re-running the same command
reuses the staged attempts and continues. The staging folder is deleted when the dataset is complete, and
the settings are recorded in ``<root>/meta/caat_collect.json``: re-running the same command on a finished
dataset does nothing; different settings (or a dataset not written here) are refused, naming what differs.

Saved alongside the data: one no-contact reference image per tactile sensor at
``<root>/meta/tactile_reference/<sensor>.png`` (for the policy's ``image`` reference mode).

``--env.tactile_format=taxels`` records the taxel form instead of the tactile images:
``observation.tactile.tactile_left`` / ``_right`` (float32 (3, rows, cols): depth, shear x, shear y in mm) and
``observation.tactile.wrench_left`` / ``_right`` (float32 (6,): force N, torque N m in the pad frame), with
the no-contact baselines (zeros) as ``<root>/meta/tactile_reference/<name>.npy`` (docs/envs.md, "Taxel form").
With ``--env.tactile_window=T`` > 1 each holds the last T samples at 100 Hz, oldest first: (T, 3, rows, cols)
and (T, 6); train on them with ``--policy.tactile_window=true``.
"""

import json
import logging
import multiprocessing as mp
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_caat.envs.configuration_caat_tactile import (
    CAMERAS,
    TACTILE_SENSORS,
    WRENCH_SENSORS,
    CaatTactileEnvConfig,
)
from lerobot_caat.envs.constants import (
    ACTION_NAMES,
    TACTILE_OBS_GROUP,
    TAXEL_AXES,
    WRENCH_NAMES,
    taxel_grid,
    window_axis,
)

logger = logging.getLogger(__name__)

STATE_NAMES = ["x", "y", "z", "yaw", "finger_left", "finger_right", "grip_command"]
STAGING_VERSION = 1
# Written into a finished dataset: the settings it was collected with.
COLLECT_RECORD = "meta/caat_collect.json"


@dataclass
class CollectDatasetConfig:
    """Where and how to write the dataset (mirrors ``lerobot-record``'s ``--dataset.*``)."""

    repo_id: str = "local/caat_tactile"
    root: str | None = None  # default: $HF_LEROBOT_HOME/<repo_id>
    video: bool = False  # False: lossless PNG images in parquet (default); True: AV1/H.264 video (lossy)
    push_to_hub: bool = False
    private: bool = False
    tags: list[str] | None = None
    image_writer_threads: int = 4


@dataclass
class CollectConfig:
    env: CaatTactileEnvConfig = field(default_factory=CaatTactileEnvConfig)
    dataset: CollectDatasetConfig = field(default_factory=CollectDatasetConfig)
    num_episodes: int = 50  # successful episodes to keep
    seed: int = 0
    num_workers: int | None = None  # default: number of CPU cores (at most 8)
    max_attempts: int | None = None  # default: 3 * num_episodes + 20
    resume: bool = True  # reuse staged attempts of an interrupted run with the same settings
    expert_touch_blind: bool = False  # collect the touch-blind expert instead (diagnostics only)

    def __post_init__(self) -> None:
        if self.num_episodes < 1:
            raise ValueError(f"--num_episodes={self.num_episodes} is invalid: expected >= 1.")
        if self.num_workers is not None and self.num_workers < 1:
            raise ValueError(f"--num_workers={self.num_workers} is invalid: expected >= 1.")
        if self.max_attempts is not None and self.max_attempts < self.num_episodes:
            raise ValueError(
                f"--max_attempts={self.max_attempts} is invalid: expected >= --num_episodes={self.num_episodes}."
            )


# ---------------------------------------------------------------------------------------------------------
# Episode rollout (runs in workers)
# ---------------------------------------------------------------------------------------------------------
_WORKER_ENV = None


def _make_env(env_cfg: CaatTactileEnvConfig):
    from lerobot_caat.envs.tactile_env import CaatTactileEnv

    kw = dict(env_cfg.gym_kwargs)
    kw.pop("max_episode_steps")
    return CaatTactileEnv(task=env_cfg.task, **kw)


def expert_seed(seed: int, index: int) -> int:
    return (seed * 1_000_003 + index * 7919 + 12345) % (2**31)


def touch_array_names(tactile_format: str) -> tuple[str, ...]:
    """The per-sensor touch arrays of a collection: tactile images, or taxel arrays and pad wrenches."""
    return TACTILE_SENSORS if tactile_format == "rgb" else (*TACTILE_SENSORS, *WRENCH_SENSORS)


def run_expert_episode(env, env_seed: int, exp_seed: int, max_steps: int, touch_blind: bool = False) -> dict:
    """Roll out the scripted expert; returns per-frame arrays (obs_t, action_t pairs) and the outcome.

    The touch arrays are keyed by sensor name (``tactile_left``, ...; taxel form: also ``wrench_left``, ...)."""
    obs, info = env.reset(seed=env_seed)
    expert = env.task_spec.make_expert(exp_seed, touch_blind=touch_blind)
    fmt = getattr(env, "tactile_format", "rgb")
    touch = touch_array_names(fmt)
    frames: dict[str, list] = {k: [] for k in (*CAMERAS, *touch, "state", "action", "contact")}
    success = False
    for _ in range(max_steps):
        action = expert.act(obs)
        for k in CAMERAS:
            frames[k].append(obs["pixels"][k])
        for k in touch:
            frames[k].append(obs["pixels"][k] if fmt == "rgb" else obs[f"{TACTILE_OBS_GROUP}.{k}"])
        frames["state"].append(obs["agent_pos"])
        frames["action"].append(action)
        frames["contact"].append(info["contact"])
        obs, _, terminated, truncated, info = env.step(action)
        if info["is_success"]:
            success = True
        if terminated or truncated:
            break
    out = {k: np.stack(v) for k, v in frames.items()}
    metrics = {
        k: float(v) for k, v in info.items() if isinstance(v, int | float | np.floating) and k != "is_success"
    }
    return {"arrays": out, "success": success, "failure": str(info.get("failure", "")), "metrics": metrics}


def _worker_init(env_cfg_dict: dict) -> None:
    global _WORKER_ENV
    _WORKER_ENV = _make_env(CaatTactileEnvConfig(**env_cfg_dict))


def _stage_path(staging: Path, index: int, ok: bool) -> Path:
    return staging / f"ep_{index:06d}.{'npz' if ok else 'fail.json'}"


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _run_and_stage(job: tuple[int, int, int, int, bool, str]) -> tuple[int, bool, int, str]:
    index, env_seed, exp_seed, max_steps, touch_blind, staging = job
    ep = run_expert_episode(_WORKER_ENV, env_seed, exp_seed, max_steps, touch_blind)
    n = len(ep["arrays"]["action"])
    staging_p = Path(staging)
    meta = {
        "index": index,
        "env_seed": env_seed,
        "steps": n,
        "failure": ep["failure"],
        "metrics": ep["metrics"],
    }
    if ep["success"]:
        arrays = dict(ep["arrays"])
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        _write_atomic(_stage_path(staging_p, index, True), lambda f: np.savez(f, **arrays))
    else:
        _write_atomic(_stage_path(staging_p, index, False), lambda f: f.write(json.dumps(meta).encode()))
    return index, ep["success"], n, ep["failure"]


# ---------------------------------------------------------------------------------------------------------
# Dataset writing
# ---------------------------------------------------------------------------------------------------------
def dataset_features(env_cfg: CaatTactileEnvConfig, video: bool) -> dict[str, dict]:
    """LeRobotDataset feature spec written by the collector."""
    vis = "video" if video else "image"
    feats: dict[str, dict] = {
        "observation.images.front": {
            "dtype": vis,
            "shape": (env_cfg.observation_height, env_cfg.observation_width, 3),
            "names": ["height", "width", "channels"],
        },
    }
    if env_cfg.tactile_format == "rgb":
        for s in TACTILE_SENSORS:
            feats[f"observation.images.{s}"] = {
                "dtype": vis,
                "shape": (env_cfg.tactile_height, env_cfg.tactile_width, 3),
                "names": ["height", "width", "channels"],
            }
    else:
        grid = taxel_grid(env_cfg.tactile_height, env_cfg.tactile_width)
        taxels, wrench = {"shape": (3, *grid), "names": TAXEL_AXES}, {"shape": (6,), "names": WRENCH_NAMES}
        # axis names for the multi-dim window (as TAXEL_AXES are)
        if window := window_axis(env_cfg.tactile_window):
            taxels = {"shape": (*window, *taxels["shape"]), "names": ["samples", *TAXEL_AXES]}
            wrench = {"shape": (*window, 6), "names": ["samples", "wrench"]}
        for s in TACTILE_SENSORS:
            feats[_dataset_key(s, "taxels")] = {"dtype": "float32", **taxels}
        for w in WRENCH_SENSORS:
            feats[_dataset_key(w, "taxels")] = {"dtype": "float32", **wrench}
    feats["observation.state"] = {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": STATE_NAMES}
    feats["action"] = {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)}
    feats["observation.contact"] = {"dtype": "float32", "shape": (2,), "names": ["left", "right"]}
    return feats


def _dataset_key(name: str, tactile_format: str) -> str:
    """Dataset key of a touch array: the image key, or the taxel form's ``observation.tactile.<name>``."""
    return (
        f"observation.images.{name}" if tactile_format == "rgb" else f"observation.{TACTILE_OBS_GROUP}.{name}"
    )


def save_tactile_references(root: Path, env_cfg: CaatTactileEnvConfig) -> dict[str, Path]:
    """Write the no-contact reference of each tactile sensor to ``meta/tactile_reference/<s>.png`` (RGB form),
    or the taxel form's baselines (float32 zeros, also one per wrench) to ``meta/tactile_reference/<s>.npy``."""
    import cv2

    from lerobot_caat.envs.tactile_env import GelSightRenderer

    out_dir = root / "meta" / "tactile_reference"
    out_dir.mkdir(parents=True, exist_ok=True)
    if env_cfg.tactile_format != "rgb":
        feats = dataset_features(env_cfg, video=False)
        paths = {}
        for s in touch_array_names(env_cfg.tactile_format):
            paths[s] = out_dir / f"{s}.npy"
            np.save(paths[s], np.zeros(feats[_dataset_key(s, env_cfg.tactile_format)]["shape"], np.float32))
        return paths
    ref = GelSightRenderer(env_cfg.tactile_height, env_cfg.tactile_width).reference()
    paths = {}
    for s in TACTILE_SENSORS:
        p = out_dir / f"{s}.png"
        cv2.imwrite(str(p), cv2.cvtColor(ref, cv2.COLOR_RGB2BGR))
        paths[s] = p
    return paths


def build_dataset(cfg: CollectConfig, root: Path, staged: list[Path]) -> Any:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if root.exists():
        shutil.rmtree(root)  # a partial build from an interrupted run: rebuild from the staging folder
    ds = LeRobotDataset.create(
        repo_id=cfg.dataset.repo_id,
        fps=cfg.env.fps,
        features=dataset_features(cfg.env, cfg.dataset.video),
        root=root,
        robot_type="caat_tactile_gripper",
        use_videos=cfg.dataset.video,
        image_writer_threads=cfg.dataset.image_writer_threads,
    )
    task = _make_task_description(cfg.env.task)
    from tqdm import tqdm

    for path in tqdm(staged, desc="writing dataset", unit="ep"):
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files if k != "meta"}
        for t in range(len(arrays["action"])):
            frame = {f"observation.images.{k}": arrays[k][t] for k in CAMERAS}
            for k in touch_array_names(cfg.env.tactile_format):
                frame[_dataset_key(k, cfg.env.tactile_format)] = arrays[k][t]
            frame["observation.state"] = arrays["state"][t].astype(np.float32)
            frame["action"] = arrays["action"][t].astype(np.float32)
            frame["observation.contact"] = arrays["contact"][t].astype(np.float32)
            frame["task"] = task
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    save_tactile_references(root, cfg.env)
    return ds


def _make_task_description(task: str) -> str:
    from lerobot_caat.envs.tasks import TASKS

    return TASKS[task].description


# ---------------------------------------------------------------------------------------------------------
# Collection (staging, resume, the finished-dataset record)
# ---------------------------------------------------------------------------------------------------------
def _staging_signature(cfg: CollectConfig) -> dict:
    env = asdict(cfg.env)
    env.pop("features", None)
    env.pop("features_map", None)
    # Only changes render() (eval videos), never the recorded data; collections made before it existed match.
    env.pop("render_tactile", None)
    # Recorded only when not the default, so RGB collections (and those made before the option) match.
    if env.get("tactile_format") == "rgb":
        env.pop("tactile_format")
    if env.get("tactile_window") == 1:
        env.pop("tactile_window")
    return {"version": STAGING_VERSION, "env": env, "seed": cfg.seed, "touch_blind": cfg.expert_touch_blind}


def _collection_record(cfg: CollectConfig) -> dict:
    """What determines a finished dataset's content (worker count and attempt budget do not)."""
    return {**_staging_signature(cfg), "num_episodes": cfg.num_episodes, "video": cfg.dataset.video}


def _finished_dataset_differences(cfg: CollectConfig, root: Path) -> str:
    """'' when ``root`` holds the dataset these settings would collect, else what differs."""
    path = root / COLLECT_RECORD
    if not path.exists():
        return f"not written by lerobot-caat-collect: no {COLLECT_RECORD}"
    old, new = json.loads(path.read_text()), json.loads(json.dumps(_collection_record(cfg), sort_keys=True))
    for record in (old, new):  # a record without them is an RGB collection, one sample per frame
        if isinstance(record.get("env"), dict):
            record["env"].setdefault("tactile_format", "rgb")
            record["env"].setdefault("tactile_window", 1)
    keys = sorted(k for k in {*old, *new} if old.get(k) != new.get(k))
    if "env" in keys:
        keys.remove("env")
        keys += [
            f"env.{k}" for k in sorted({*old["env"], *new["env"]}) if old["env"].get(k) != new["env"].get(k)
        ]
    return (
        ""
        if not keys
        else "collected with different settings: "
        + ", ".join(f"{k} was {_lookup(old, k)!r}, now {_lookup(new, k)!r}" for k in keys)
    )


def _lookup(record: dict, dotted: str):
    for part in dotted.split("."):
        record = record.get(part) if isinstance(record, dict) else None
    return record


def _prepare_staging(cfg: CollectConfig, root: Path) -> Path:
    staging = Path(str(root) + ".staging")
    sig_path = staging / "collect_config.json"
    sig = _staging_signature(cfg)
    if staging.exists() and cfg.resume and sig_path.exists():
        old = json.loads(sig_path.read_text())
        if old != json.loads(json.dumps(sig)):
            diff = sorted(
                k
                for k in set(old) | set(sig)
                if json.dumps(old.get(k), sort_keys=True) != json.dumps(sig.get(k), sort_keys=True)
            )
            raise ValueError(
                f"Staged attempts in {staging} were collected with different settings ({diff}). "
                "Re-run with the original settings, or pass --resume=false to discard them."
            )
        return staging
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    sig_path.write_text(json.dumps(sig, indent=2))
    return staging


def _scan_staging(staging: Path) -> dict[int, bool]:
    done: dict[int, bool] = {}
    for p in staging.iterdir():
        if p.name.startswith("ep_") and not p.name.endswith(".tmp"):
            idx = int(p.name[3:9])
            done[idx] = p.name.endswith(".npz")
        elif p.name.endswith(".tmp"):
            p.unlink()  # torn write from an interrupted run
    return done


class _AttemptLedger:
    """Outcomes of the staged attempts; the dataset is the first ``num_episodes`` successes in attempt order."""

    def __init__(self, cfg: CollectConfig, staging: Path, done: dict[int, bool]):
        self.cfg, self.staging, self.done = cfg, staging, done
        self.max_attempts = cfg.max_attempts or 3 * cfg.num_episodes + 20

    def success_prefix(self) -> tuple[int, int]:
        """Successes/failures among the contiguous staged prefix that counts towards the dataset."""
        s = f = 0
        for i in range(self.max_attempts):
            if i not in self.done or s >= self.cfg.num_episodes:
                break
            s, f = (s + 1, f) if self.done[i] else (s, f + 1)
        return s, f

    def pending(self):
        """Jobs of the attempts not staged yet, in attempt order."""
        cfg = self.cfg
        for i in range(self.max_attempts):
            if i not in self.done:
                yield (
                    i,
                    cfg.seed + i,
                    expert_seed(cfg.seed, i),
                    cfg.env.max_episode_steps,
                    cfg.expert_touch_blind,
                    str(self.staging),
                )

    def kept(self) -> list[int]:
        return sorted(i for i, ok in self.done.items() if ok)[: self.cfg.num_episodes]


def existing_dataset_is_complete(cfg: CollectConfig, root: Path) -> bool:
    """True when ``root`` already holds this collection; refuses a different dataset at ``root``."""
    staging_exists = Path(str(root) + ".staging").exists()
    if not (root.exists() and (root / "meta" / "info.json").exists() and not staging_exists):
        return False
    differences = _finished_dataset_differences(cfg, root)
    if differences:
        raise FileExistsError(
            f"A dataset already exists at {root} ({differences}). Choose another --dataset.root or delete it first."
        )
    print(
        f"Dataset at {root} already holds the {cfg.num_episodes} requested episodes, collected with "
        "these settings: nothing to collect."
    )
    return True


def _run_attempts(cfg: CollectConfig, ledger: _AttemptLedger) -> None:
    """Run and stage attempts (in worker processes) until enough successes, with a progress bar."""
    from tqdm import tqdm

    s0, f0 = ledger.success_prefix()
    if ledger.done:
        logger.info(
            f"Resuming from {ledger.staging}: {len(ledger.done)} staged attempts ({s0} usable successes)."
        )
    pbar = tqdm(total=cfg.num_episodes, initial=s0, desc=f"collecting {cfg.env.task}", unit="ep")
    pbar.set_postfix(discarded=f0)

    def record(idx: int, ok: bool) -> bool:
        ledger.done[idx] = ok
        s, f = ledger.success_prefix()
        pbar.n = s
        pbar.set_postfix(discarded=f, refresh=False)
        pbar.refresh()
        return s >= cfg.num_episodes

    if s0 < cfg.num_episodes:
        env_cfg_dict = {k: v for k, v in asdict(cfg.env).items() if k not in ("features", "features_map")}
        workers = cfg.num_workers or min(8, os.cpu_count() or 1)
        if workers == 1:
            _worker_init(env_cfg_dict)
            for job in ledger.pending():
                idx, ok, _, _ = _run_and_stage(job)
                if record(idx, ok):
                    break
        else:
            ctx = mp.get_context("forkserver")
            with ctx.Pool(workers, initializer=_worker_init, initargs=(env_cfg_dict,)) as pool:
                for idx, ok, _, _ in pool.imap(_run_and_stage, ledger.pending(), chunksize=1):
                    if record(idx, ok):
                        pool.terminate()
                        break
    pbar.close()


def collect(cfg: CollectConfig) -> Path:
    """Run the collection; returns the dataset root."""
    from lerobot.utils.constants import HF_LEROBOT_HOME

    root = Path(cfg.dataset.root) if cfg.dataset.root else HF_LEROBOT_HOME / cfg.dataset.repo_id
    if existing_dataset_is_complete(cfg, root):
        return root
    staging = _prepare_staging(cfg, root)
    ledger = _AttemptLedger(cfg, staging, _scan_staging(staging))
    t0 = time.perf_counter()
    _run_attempts(cfg, ledger)
    s, f = ledger.success_prefix()
    if s < cfg.num_episodes:
        raise RuntimeError(
            f"Only {s} successful episodes in {ledger.max_attempts} attempts ({f} discarded); raise --max_attempts."
        )
    kept = ledger.kept()
    discarded = sum(1 for i, ok in ledger.done.items() if not ok and i < kept[-1])
    logger.info(
        f"{cfg.num_episodes} successful episodes, {discarded} discarded, in {time.perf_counter() - t0:.1f} s."
    )
    print(f"Kept {cfg.num_episodes} successful episodes; discarded {discarded} failed attempts.")

    ds = build_dataset(cfg, root, [_stage_path(staging, i, True) for i in kept])
    # What was collected, so that re-running the same command finds the dataset complete.
    (root / COLLECT_RECORD).write_text(json.dumps(_collection_record(cfg), indent=2, sort_keys=True))
    shutil.rmtree(staging, ignore_errors=True)
    print(
        f"Dataset written to {root} ({ds.meta.total_episodes} episodes, {ds.meta.total_frames} frames) "
        f"in {time.perf_counter() - t0:.1f} s."
    )
    if cfg.dataset.push_to_hub:
        ds.push_to_hub(tags=cfg.dataset.tags, private=cfg.dataset.private)
    return root
