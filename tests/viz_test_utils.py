"""Helpers of the visualisation tests: tiny real checkpoints (config + weights + processors) without training."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from caat_test_utils import CAM_SIZE, CAMERA_KEY, STATE_DIM, TACTILE_SIZE, TINY_ACT, TINY_CAAT, TINY_DIFFUSION

# Env observations at the tests' sizes (the env's defaults are 96 / 64).
SMALL_ENV = {"observation_height": CAM_SIZE, "observation_width": CAM_SIZE}
SMALL_ENV |= {"tactile_height": TACTILE_SIZE, "tactile_width": TACTILE_SIZE}


def tiny_fields(policy_type: str, tokenizer: Path | None = None) -> dict:
    """Config fields of the tiny size of ``policy_type`` (the sizes the backbones' own tests use)."""
    if policy_type == "caat_act":
        return {**TINY_ACT, **TINY_CAAT}
    if policy_type == "caat_diffusion":
        return {**TINY_DIFFUSION, **TINY_CAAT}
    from caat_pi0_test_utils import TINY_CAAT_FIELDS, TINY_PI0_FIELDS

    return {**TINY_PI0_FIELDS, **TINY_CAAT_FIELDS, "tokenizer_name": str(tokenizer)}


def save_checkpoint(policy_type: str, out: Path, fields: dict, ds_meta=None, env_cfg=None) -> Path:
    """A real checkpoint folder (``config.json``, ``model.safetensors``, processors) of a freshly built policy.

    Features come from the dataset (``ds_meta``, with its stats) or the env (``env_cfg``, no stats: the
    normaliser passes values through), as ``make_policy`` derives them in training and evaluation.
    """
    import torch
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    torch.manual_seed(0)
    config = make_policy_config(policy_type, **fields)
    policy = make_policy(config, ds_meta=ds_meta, env_cfg=env_cfg)
    preprocessor, postprocessor = make_pre_post_processors(
        policy.config, dataset_stats=None if ds_meta is None else ds_meta.stats
    )
    out.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(out)
    preprocessor.save_pretrained(out)
    postprocessor.save_pretrained(out)
    return out


def write_dataset_without(root: Path, missing: str, repo_id: str = "local/caat_viz_missing") -> Path:
    """A one-episode LeRobotDataset like the tests' tiny one, without the key ``missing``."""
    from caat_test_utils import TACTILE_KEYS, synthetic_tactile_frame
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    image = {"dtype": "image", "names": ["height", "width", "channels"]}
    features = {
        CAMERA_KEY: {**image, "shape": (CAM_SIZE, CAM_SIZE, 3)},
        **{k: {**image, "shape": (TACTILE_SIZE, TACTILE_SIZE, 3)} for k in TACTILE_KEYS},
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (4,), "names": None},
    }
    features.pop(missing)
    ds = LeRobotDataset.create(repo_id, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for t in range(3):
        frame = {
            CAMERA_KEY: rng.integers(0, 255, (CAM_SIZE, CAM_SIZE, 3), dtype=np.uint8),
            **{k: synthetic_tactile_frame(rng, t > 1) for k in TACTILE_KEYS},
            "observation.state": rng.normal(size=STATE_DIM).astype(np.float32),
            "action": rng.normal(size=4).astype(np.float32),
            "task": "lift the bottle",
        }
        frame.pop(missing)
        ds.add_frame(frame)
    ds.save_episode()
    ds.finalize()
    return root


def video_frame_count(path: Path) -> int:
    """Frames decoded from an MP4 (PyAV)."""
    import av

    with av.open(str(path)) as container:
        return sum(1 for _ in container.decode(video=0))
