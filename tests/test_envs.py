"""caat_tactile MuJoCo envs: API compliance, determinism, contact labels, tactile reference, experts, config."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import lerobot_caat.envs  # noqa: E402, F401  (registers the env type and gym ids)
from lerobot_caat.envs.constants import TASK_NAMES  # noqa: E402

SMALL = {"observation_height": 32, "observation_width": 32, "tactile_height": 16, "tactile_width": 16}


def make(task: str, **kw):
    from lerobot_caat.envs.tactile_env import CaatTactileEnv

    return CaatTactileEnv(task, **{**SMALL, **kw})


def rollout(env, seed: int, steps: int | None = None, touch_blind: bool = False):
    obs, info = env.reset(seed=seed)
    expert = env.task_spec.make_expert(seed + 10_000, touch_blind=touch_blind)
    trace = [(obs, info)]
    for _ in range(steps or env.task_spec.max_episode_steps):
        obs, _, term, trunc, info = env.step(expert.act(obs))
        trace.append((obs, info))
        if term or trunc:
            break
    return trace


@pytest.mark.parametrize("task", TASK_NAMES)
def test_env_checker(task):
    from gymnasium.utils.env_checker import check_env

    env = make(task)
    check_env(env, skip_render_check=False)
    obs, _ = env.reset(seed=0)
    assert set(obs["pixels"]) == {"front", "tactile_left", "tactile_right"}
    assert obs["pixels"]["front"].shape == (32, 32, 3) and obs["pixels"]["front"].dtype == np.uint8
    assert obs["pixels"]["tactile_left"].shape == (16, 16, 3)
    assert obs["agent_pos"].dtype == np.float32 and obs["agent_pos"].shape == (7,)
    assert env.render().shape == (256, 256, 3)
    env.close()


def test_gym_make_registered_id_and_time_limit():
    env = gym.make("caat_tactile/LiftBottle-v0", **SMALL)
    assert env.spec.max_episode_steps == 150
    obs, _ = env.reset(seed=1)
    assert env.unwrapped.task_description
    env.close()


def test_closing_or_dropping_one_env_leaves_another_envs_frames_intact():
    """Freeing one env's renderer must not delete a live env's GL objects (its frames came out black)."""
    import gc

    closed, dropped = make("LiftBottle-v0"), make("LiftBottle-v0")
    closed.reset(seed=0)
    dropped.reset(seed=0)
    live = make("LiftBottle-v0")
    expected = live.reset(seed=0)[0]["pixels"]["front"]  # the live env's context is now the current one
    closed.close()
    np.testing.assert_array_equal(live.reset(seed=0)[0]["pixels"]["front"], expected)
    del dropped  # never closed: the renderer frees itself in __del__
    gc.collect()
    np.testing.assert_array_equal(live.reset(seed=0)[0]["pixels"]["front"], expected)
    live.close()


@pytest.mark.parametrize("task", ["LiftBottle-v0", "InsertTube-v0"])
def test_deterministic_per_seed(task):
    a, b = make(task), make(task)
    ta, tb = rollout(a, 3, steps=25), rollout(b, 3, steps=25)
    assert len(ta) == len(tb)
    for (oa, ia), (ob, ib) in zip(ta, tb, strict=True):
        for k in oa["pixels"]:
            np.testing.assert_array_equal(oa["pixels"][k], ob["pixels"][k])
        np.testing.assert_array_equal(oa["agent_pos"], ob["agent_pos"])
        np.testing.assert_array_equal(ia["contact"], ib["contact"])
    other = rollout(make(task), 4, steps=5)
    assert not np.array_equal(other[0][0]["agent_pos"], ta[0][0]["agent_pos"])


def test_contact_labels_match_mujoco_contacts_and_tactile_reference():
    env = make("LiftBottle-v0", tactile_height=32, tactile_width=32)
    obs, info = env.reset(seed=0)
    expert = env.task_spec.make_expert(0)
    ref = env.tactile_reference()
    seen = {0.0: 0, 1.0: 0}
    m, d = env.model, env.data
    for _ in range(70):
        obs, _, term, _, info = env.step(expert.act(obs))
        for k, (pad, sensor) in enumerate(zip(env.pad_geoms, ("tactile_left", "tactile_right"), strict=True)):
            yaw = env.hand_yaw
            face_normal = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
            truth = any(
                (
                    (c.geom1 == pad and m.geom_bodyid[c.geom2] not in env.gripper_bodies)
                    or (c.geom2 == pad and m.geom_bodyid[c.geom1] not in env.gripper_bodies)
                )
                and abs(c.frame[:3] @ face_normal) > 0.5
                for c in d.contact[: d.ncon]
            )
            assert info["contact"][k] == float(truth)
            diff = np.abs(obs["pixels"][sensor].astype(float) - ref[sensor].astype(float))
            if truth:
                seen[1.0] += 1
                assert diff.max() > 40, "in contact, the tactile image must differ clearly from the reference"
            else:
                seen[0.0] += 1
                assert diff.mean() < 6 and np.percentile(diff, 99) < 20, "off contact: reference up to noise"
        if term:
            break
    assert seen[0.0] > 5 and seen[1.0] > 5


@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_succeeds_and_reports_touch_metric(task):
    env = make(task)
    for seed in range(3):
        trace = rollout(env, seed)
        info = trace[-1][1]
        assert info["is_success"], f"{task} expert failed on seed {seed}: {info['failure']}"
    metric = env.task_spec.touch_metric
    assert metric in info


@pytest.mark.parametrize("task", ["LiftBottle-v0", "PutBottleInShelf-v0"])
def test_contact_at_start_option(task):
    env = make(task)
    _, info = env.reset(seed=0, options={"contact_at_start": True})
    assert info["contact"].tolist() == [1.0, 1.0]
    _, info = env.reset(seed=0, options={"contact_at_start": False})
    assert info["contact"].tolist() == [0.0, 0.0]
    trace = rollout(make(task, contact_at_start=False), 1)
    assert trace[-1][1]["is_success"]


def test_bad_configuration_errors_list_valid_values():
    from lerobot.envs.factory import make_env_config

    with pytest.raises(ValueError, match=r"Valid tasks: \['LiftBottle-v0'"):
        make_env_config("caat_tactile", task="LiftBotle-v0")
    with pytest.raises(ValueError, match=r"tactile_height=512.*\[16, 256\]"):
        make_env_config("caat_tactile", task="LiftBottle-v0", tactile_height=512)
    from lerobot_caat.envs.tactile_env import CaatTactileEnv

    with pytest.raises(ValueError, match="Valid tasks"):
        CaatTactileEnv("Nope-v0")
    with pytest.raises(ValueError, match=r"tactile_width=8"):
        CaatTactileEnv("LiftBottle-v0", tactile_width=8)


def test_lerobot_make_env_and_features():
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    cfg = make_env_config("caat_tactile", task="PullOutKey-v0", **SMALL)
    assert cfg.gym_kwargs["max_episode_steps"] == 150
    feats = env_to_policy_features(cfg)
    assert set(feats) == {
        "action",
        "observation.state",
        "observation.images.front",
        "observation.images.tactile_left",
        "observation.images.tactile_right",
    }
    assert feats["observation.images.tactile_left"].shape == (3, 16, 16)
    vec = make_env(cfg, n_envs=1)["caat_tactile"][0]
    obs, _ = vec.reset(seed=[0])
    batch = preprocess_observation(obs)
    assert batch["observation.images.tactile_right"].shape == (1, 3, 16, 16)
    assert batch["observation.state"].shape == (1, 7)
    assert vec.unwrapped.metadata["render_fps"] == 20
    vec.close()


def test_async_vector_env_as_lerobot_eval_uses_it():
    """lerobot-eval with --eval.batch_size>1 runs AsyncVectorEnv workers and reads `task`/`task_description`
    from them: what they send back must pickle."""
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.envs.utils import check_env_attributes_and_types

    cfg = make_env_config("caat_tactile", task="LiftBottle-v0", **SMALL)
    vec = make_env(cfg, n_envs=2, use_async_envs=True)["caat_tactile"][0]
    try:
        assert isinstance(vec, gym.vector.AsyncVectorEnv)
        check_env_attributes_and_types(vec)
        assert list(vec.call("task")) == list(vec.call("task_description")) and isinstance(
            vec.call("task")[0], str
        )
        vec.reset(seed=[0, 1])
        obs, *_ = vec.step(np.zeros((2, 5), dtype=np.float32))
        assert obs["pixels"]["tactile_left"].shape == (2, 16, 16, 3)
    finally:
        vec.close()


def test_import_is_cheap_and_picks_gl_backend():
    import subprocess
    import sys

    code = (
        "import os, sys; os.environ.pop('MUJOCO_GL', None);"
        "import lerobot_caat.envs;"
        "assert 'mujoco' not in sys.modules, 'importing lerobot_caat.envs must not import mujoco';"
        "print(os.environ['MUJOCO_GL'])"
    )
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip().splitlines()[-1] in ("egl", "osmesa")
