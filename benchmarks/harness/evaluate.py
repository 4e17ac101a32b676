"""Evaluate a checkpoint in the caat_tactile env with LeRobot's own rollout, keeping every episode's ``info``.

``lerobot-eval``'s ``eval_info.json`` keeps success and rewards only. Here each sub-env is wrapped so its
final ``info`` (success, failure reason, the task's touch-use metrics) is kept per episode, and the rollout
itself is LeRobot's ``lerobot.scripts.lerobot_eval.rollout`` with the checkpoint's own processors, as in
``lerobot-eval``. Two ablations replace what the tactile sensors show, before the policy's processors see it:

- ``frozen``: every tactile frame is the env's no-contact reference image (the policy never feels contact);
- ``shuffled``: the tactile frames come from another episode (the scripted expert at a donor seed), so touch
  is realistic but unrelated to what the gripper holds.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from lerobot_caat.cli_args import cli_value
from lerobot_caat.envs.configuration_caat_tactile import CaatTactileEnvConfig
from lerobot_caat.envs.constants import TACTILE_OBS_GROUP

ABLATION_NONE = "none"


class TactileAblation(gym.Wrapper):
    """Replace what touch shows in every observation (``frozen`` or ``shuffled``; ``none`` = pass): the tactile
    images (RGB form), or the taxel arrays and pad wrenches (``tactile_format="taxels"``)."""

    def __init__(self, env: gym.Env, mode: str, donor_seed_offset: int):
        super().__init__(env)
        if mode not in (ABLATION_NONE, "frozen", "shuffled"):
            raise ValueError(f"ablation mode must be 'none', 'frozen' or 'shuffled', got {mode!r}.")
        self.mode = mode
        self.donor_seed_offset = donor_seed_offset
        self._donor: dict[str, np.ndarray] | None = None
        self._t = 0
        from lerobot_caat.envs.collection import touch_array_names

        self._rgb = env.unwrapped.tactile_format == "rgb"
        self._touch = touch_array_names(env.unwrapped.tactile_format)

    def _donor_frames(self, seed: int) -> dict[str, np.ndarray]:
        from lerobot_caat.envs.collection import expert_seed, run_expert_episode

        base = self.env.unwrapped
        donor_seed = seed + self.donor_seed_offset
        episode = run_expert_episode(
            base, donor_seed, expert_seed(donor_seed, 0), base.task_spec.max_episode_steps
        )
        return {s: episode["arrays"][s] for s in self._touch}

    def _replace(self, obs: dict[str, Any]) -> dict[str, Any]:
        if self.mode == ABLATION_NONE:
            return obs
        replaced = {}
        for s in self._touch:
            if self.mode == "frozen":
                replaced[s] = self._reference[s]
            else:
                frames = self._donor[s]
                replaced[s] = frames[min(self._t, len(frames) - 1)]
        if self._rgb:  # images sit under "pixels"; the taxel form's arrays at the top level
            return {**obs, "pixels": {**obs["pixels"], **replaced}}
        return {**obs, **{f"{TACTILE_OBS_GROUP}.{s}": v for s, v in replaced.items()}}

    def reset(self, *, seed=None, options=None):
        if self.mode == "shuffled":
            # The donor rollout runs on this env's simulator, so it goes first and the real reset follows.
            self._donor = self._donor_frames(int(seed if seed is not None else 0))
        obs, info = self.env.reset(seed=seed, options=options)
        if self.mode == "frozen":
            self._reference = self.env.unwrapped.tactile_reference()
        self._t = 0
        return self._replace(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        return self._replace(obs), reward, terminated, truncated, info


class EpisodeInfoRecorder(gym.Wrapper):
    """Keeps the last ``info`` of the current episode and its length."""

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.last_info, self.steps = info, 0
        return obs, info

    def step(self, action):
        out = self.env.step(action)
        self.last_info, self.steps = out[4], self.steps + 1
        return out


def make_eval_envs(env_cfg: CaatTactileEnvConfig, n_envs: int, ablation: str, donor_seed_offset: int):
    """A SyncVectorEnv like ``env_cfg.create_envs`` builds, with the recorder and ablation inside."""
    from gymnasium.vector import AutoresetMode
    from lerobot.envs.utils import FreezeAfterEpisodeEnd

    def make_one() -> gym.Env:
        env = gym.make(env_cfg.gym_id, disable_env_checker=True, **env_cfg.gym_kwargs)
        return FreezeAfterEpisodeEnd(EpisodeInfoRecorder(TactileAblation(env, ablation, donor_seed_offset)))

    return gym.vector.SyncVectorEnv([make_one for _ in range(n_envs)], autoreset_mode=AutoresetMode.SAME_STEP)


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    failure: str
    metrics: dict[str, float] = field(default_factory=dict)


@dataclass
class LoadedPolicy:
    policy: Any
    preprocessor: Any
    postprocessor: Any
    env_preprocessor: Any
    env_postprocessor: Any


def load_policy(
    checkpoint: str | Path,
    env_cfg: CaatTactileEnvConfig,
    device: str = "cpu",
    overrides: Mapping[str, object] | None = None,
) -> LoadedPolicy:
    """Policy and processors from a ``pretrained_model`` folder, built as ``lerobot-eval`` builds them;
    ``overrides`` are ``--policy.*`` settings parsed into the saved config as ``lerobot-eval`` parses them (so
    the config's own checks run, e.g. temporal ensembling needs ``n_action_steps`` 1)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    import lerobot_caat  # noqa: F401  (registers the policy types and the processor step)

    flags = [f"--{key}={cli_value(value)}" for key, value in (overrides or {}).items()]
    cfg = PreTrainedConfig.from_pretrained(str(checkpoint), cli_overrides=flags)
    cfg.pretrained_path = Path(checkpoint)
    cfg.device = device
    policy = make_policy(cfg=cfg, env_cfg=env_cfg)
    policy.eval()
    pre, post = make_pre_post_processors(
        policy_cfg=cfg,
        pretrained_path=str(checkpoint),
        preprocessor_overrides={"device_processor": {"device": device}},
    )
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=cfg)
    return LoadedPolicy(policy, pre, post, env_pre, env_post)


def episode_rows_once(path: Path, seeds: list[int], run: Callable[[], list[dict]]) -> list[dict]:
    """Per-episode rows (each with its ``seed``) kept in the JSONL file ``path``: read back when it holds exactly
    ``seeds`` (a setting finished before an interruption), else computed by ``run()`` and written there."""
    if path.exists():
        rows = [json.loads(line) for line in path.read_text().splitlines()]
        if sorted(r["seed"] for r in rows) == sorted(seeds):
            return rows
    rows = run()
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return rows


def evaluate(
    loaded: LoadedPolicy,
    env_cfg: CaatTactileEnvConfig,
    seeds: list[int],
    batch_size: int,
    ablation: str = ABLATION_NONE,
    donor_seed_offset: int = 500_000,
    progress: Any = None,
) -> tuple[list[EpisodeResult], float]:
    """Roll the policy out on ``seeds`` (in batches); per-episode results and the wall-clock seconds."""
    import lerobot.scripts.lerobot_eval as lerobot_eval

    # LeRobot's rollout draws a progress bar per batch unless it believes it runs under SLURM; the caller's
    # `progress` bar counts episodes instead.
    lerobot_eval.inside_slurm = lambda: True
    rollout = lerobot_eval.rollout

    start = time.perf_counter()
    results: list[EpisodeResult] = []
    envs = make_eval_envs(env_cfg, min(batch_size, len(seeds)), ablation, donor_seed_offset)
    try:
        for i in range(0, len(seeds), envs.num_envs):
            chunk = seeds[i : i + envs.num_envs]
            if len(chunk) < envs.num_envs:
                envs.close()
                envs = make_eval_envs(env_cfg, len(chunk), ablation, donor_seed_offset)
            with torch.no_grad():
                out = rollout(
                    envs,
                    loaded.policy,
                    loaded.env_preprocessor,
                    loaded.env_postprocessor,
                    loaded.preprocessor,
                    loaded.postprocessor,
                    seeds=chunk,
                )
            success = out["success"].any(dim=1).tolist()
            for j, sub in enumerate(envs.envs):
                recorder = sub.env  # FreezeAfterEpisodeEnd -> EpisodeInfoRecorder
                info = recorder.last_info
                metrics = {
                    k: float(_jsonable(v))
                    for k, v in info.items()
                    if isinstance(_jsonable(v), int | float) and not isinstance(v, bool) and k != "is_success"
                }
                results.append(
                    EpisodeResult(
                        seed=chunk[j],
                        success=bool(success[j]),
                        steps=int(recorder.steps),
                        failure=str(info.get("failure", "")),
                        metrics=metrics,
                    )
                )
            if progress is not None:
                progress.update(len(chunk))
    finally:
        envs.close()
    return results, time.perf_counter() - start
