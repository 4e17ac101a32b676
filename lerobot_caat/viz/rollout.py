"""Run a CAAT policy through an env episode or a recorded episode and keep one record per step.

One step is one ``select_action`` call, under ``policy.capture_attention()``. A policy that predicts a chunk
of actions only runs its model every ``n_action_steps`` calls; the steps in between reuse the last record
(``record_step`` says which step computed it).

- Env episodes go through LeRobot's own ``lerobot_eval.rollout`` (``preprocess_observation``, the env and
  policy processors, ``policy.reset()``, the same stopping rule as ``lerobot-eval``); its per-step callback
  reads the record.
- Recorded episodes are read with ``LeRobotDataset`` and fed frame by frame through the policy's processors,
  as an env observation would be (``observation.*`` keys and the task only).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from lerobot_caat.viz.attention_maps import StepAttention, summarise
from lerobot_caat.viz.tokens import CameraGeometry, camera_geometries, key_map


@dataclass
class EpisodeTrace:
    """Everything the pictures of one episode are drawn from."""

    # Where it came from: {"env_seed": s} or {"dataset": repo_id, "episode": n}.
    source: dict
    # Per image key, one uint8 HWC frame per step (what the policy was given).
    images: dict[str, list[np.ndarray]] = field(default_factory=dict)
    # One summary per step, and the step whose model call produced it.
    steps: list[StepAttention] = field(default_factory=list)
    record_step: list[int] = field(default_factory=list)
    # (T, A) actions the policy returned (after its postprocessor).
    actions: list[np.ndarray] = field(default_factory=list)
    # (T, S) ground-truth contact per sensor when known (env info / the dataset's contact label), else None.
    contact_gt: list[np.ndarray] | None = None
    success: bool | None = None

    def __len__(self) -> int:
        return len(self.steps)


def to_uint8_image(frame: torch.Tensor) -> np.ndarray:
    """(C, H, W) float in [0, 1] -> (H, W, C) uint8."""
    array = frame.detach().float().cpu().clamp(0, 1).numpy()
    return (np.transpose(array, (1, 2, 0)) * 255 + 0.5).astype(np.uint8)


class RecordCollector:
    """Reads the policy's attention record after every ``select_action`` call (the callback)."""

    def __init__(self, policy, layer: int | str, cameras: dict[str, CameraGeometry]):
        self.policy, self.layer, self.cameras = policy, layer, cameras
        self.steps: list[StepAttention] = []
        self.record_step: list[int] = []

    def __call__(self, policy) -> None:
        record = policy.last_attention
        step = len(self.steps)
        if record:  # the model ran at this step: summarise, then empty the dict it fills
            self.steps.append(summarise(policy, record, key_map(policy, record, self.cameras), self.layer))
            self.record_step.append(step)
            record.clear()
        elif self.steps:  # a queued action: hold the last record
            self.steps.append(self.steps[-1])
            self.record_step.append(self.record_step[-1])
        else:
            raise RuntimeError(
                f"{policy.name} returned its first action without running its model under capture_attention()."
            )


def image_shapes(policy) -> dict[str, tuple[int, int]]:
    """(H, W) of every camera the checkpoint was trained on."""
    return {k: tuple(ft.shape[-2:]) for k, ft in policy.config.image_features.items()}


def run_env_episode(
    env,
    policy,
    preprocessor,
    postprocessor,
    env_preprocessor,
    env_postprocessor,
    seed: int,
    layer: int | str = "mean",
) -> EpisodeTrace:
    """One episode of a (1-env) LeRobot vector env with LeRobot's ``rollout``, recording every step."""
    from lerobot.scripts.lerobot_eval import rollout

    cameras = camera_geometries(policy, image_shapes(policy))
    collector = RecordCollector(policy, layer, cameras)
    contact: list[np.ndarray] = []

    def on_render(vec_env) -> None:  # after reset and after every step: the pads' contact state
        base = vec_env.envs[0].unwrapped
        if hasattr(base, "contact_labels"):
            contact.append(np.asarray(base.contact_labels(), dtype=np.float32))

    with policy.capture_attention():
        out = rollout(
            env,
            policy,
            env_preprocessor,
            env_postprocessor,
            preprocessor,
            postprocessor,
            seeds=[seed],
            return_observations=True,
            render_callback=on_render,
            predicted_latents_callback=collector,
        )
    n_steps = out["action"].shape[1]
    observations = out["observation"]
    keys = [*policy.config.image_features, *policy.config.tactile_sensor_keys]
    images = {k: [to_uint8_image(observations[k][0, t]) for t in range(n_steps)] for k in keys}
    return EpisodeTrace(
        source={"env_seed": seed},
        images=images,
        steps=collector.steps,
        record_step=collector.record_step,
        actions=[a.numpy() for a in out["action"][0]],
        contact_gt=contact[:n_steps] if len(contact) >= n_steps else None,
        success=bool(out["success"][0].any()),
    )


def required_keys(config) -> list[str]:
    """The observation keys a checkpoint reads: its cameras, state and tactile sensors."""
    return [*config.input_features, *config.tactile_sensor_keys]


def check_keys(available, config, where: str, hint: str = "") -> None:
    """Raise a KeyError naming the keys the checkpoint needs that ``available`` lacks."""
    needed = required_keys(config)
    missing = [k for k in needed if k not in available]
    if missing:
        present = sorted(k for k in available if k.startswith("observation."))
        raise KeyError(
            f"{where} has no {missing}, which this {config.type} checkpoint needs (it reads {needed}); "
            f"{where} has {present}.{hint}"
        )


def run_dataset_episode(
    dataset,
    episode: int,
    policy,
    preprocessor,
    postprocessor,
    layer: int | str = "mean",
    contact_key: str | None = None,
) -> EpisodeTrace:
    """Replay recorded episode ``episode`` of ``dataset`` (a ``LeRobotDataset`` loaded with
    ``episodes=[episode]``) through the policy.

    The dataset's frames play the env's observations: the policy is reset first (the episode's first frame
    becomes the no-contact reference), and every frame goes through the policy's preprocessor with its
    ``observation.*`` keys and task only, as ``lerobot-eval`` gives them. The recorded actions are not used.
    """
    cameras = camera_geometries(policy, image_shapes(policy))
    collector = RecordCollector(policy, layer, cameras)
    meta = dataset.meta
    keys = [*policy.config.image_features, *policy.config.tactile_sensor_keys]
    trace = EpisodeTrace(source={"dataset": meta.repo_id, "episode": episode}, images={k: [] for k in keys})
    contact = []
    policy.reset()
    with policy.capture_attention(), torch.inference_mode():
        for index in tqdm(range(len(dataset)), desc=f"episode {episode}", leave=False):
            item = dataset[index]
            if int(item["episode_index"]) != episode:
                raise ValueError(f"the dataset was not loaded with episodes=[{episode}] only.")
            observation = {k: v for k, v in item.items() if k.startswith("observation.") and k != contact_key}
            observation["task"] = item.get("task", "")
            action = postprocessor(policy.select_action(preprocessor(observation)))
            collector(policy)
            trace.actions.append(action[0].detach().float().cpu().numpy())
            for k in keys:
                trace.images[k].append(to_uint8_image(item[k]))
            if contact_key and contact_key in item:
                contact.append(np.atleast_1d(item[contact_key].float().numpy()))
    trace.steps, trace.record_step = collector.steps, collector.record_step
    trace.contact_gt = contact or None
    return trace
