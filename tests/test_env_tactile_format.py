"""caat_tactile's taxel form (``--env.tactile_format=taxels``): keys, baseline, contact, the shared reading with
the RGB form, LeRobot's vector env, and ``lerobot-caat-collect`` (real MuJoCo, no mocks)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import lerobot_caat.envs  # noqa: E402, F401  (registers the env type and gym ids)
from lerobot_caat.envs.constants import TASK_NAMES, TAXEL_MM_PER_LEVEL  # noqa: E402

SMALL = {"observation_height": 32, "observation_width": 32, "tactile_height": 16, "tactile_width": 16}
QUIET = {"tactile_noise_std": 0.0, "tactile_drift_std": 0.0}
GRID = (12, 12)  # taxels of a 16x16 tactile image (half the resolution, at least 12)
SENSORS = ("tactile_left", "tactile_right")
WRENCHES = ("wrench_left", "wrench_right")
BIN = Path(sys.executable).parent


def make(task: str, **kw):
    from lerobot_caat.envs.tactile_env import CaatTactileEnv

    return CaatTactileEnv(task, **{**SMALL, **kw})


def test_bad_tactile_format_names_the_key_and_the_valid_values():
    import draccus
    from lerobot.envs.factory import make_env_config

    from lerobot_caat.envs.collection import CollectConfig

    with pytest.raises(ValueError, match=r"--env\.tactile_format='taxel' is invalid.*\['rgb', 'taxels'\]"):
        make_env_config("caat_tactile", task="LiftBottle-v0", tactile_format="taxel")
    with pytest.raises(draccus.utils.ParsingError) as parsed:  # as the CLI parses it: the cause is ours
        draccus.parse(CollectConfig, args=["--env.tactile_format=RGB"])
    assert "--env.tactile_format='RGB' is invalid" in str(parsed.value.__cause__)
    with pytest.raises(ValueError, match=r"tactile_format='image'.*\['rgb', 'taxels'\]"):
        make("LiftBottle-v0", tactile_format="image")


@pytest.mark.parametrize("task", TASK_NAMES)
def test_taxel_form_keys_baseline_contact_and_wrench(task):
    env = make(task, tactile_format="taxels", **QUIET)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"pixels", "agent_pos", *(f"tactile.{k}" for k in (*SENSORS, *WRENCHES))}
    assert set(obs["pixels"]) == {"front"} and obs["pixels"]["front"].shape == (32, 32, 3)
    ref = env.tactile_reference()
    assert set(ref) == {*SENSORS, *WRENCHES}
    expert = env.task_spec.make_expert(10_000)
    seen = {True: 0, False: 0}
    for _ in range(env.task_spec.max_episode_steps):
        assert env.observation_space.contains(obs)
        for k, (s, w) in enumerate(zip(SENSORS, WRENCHES, strict=True)):
            taxels, wrench = obs[f"tactile.{s}"], obs[f"tactile.{w}"]
            assert taxels.shape == (3, *GRID) and taxels.dtype == np.float32
            assert wrench.shape == (6,) and wrench.dtype == np.float32
            touching = bool(info["contact"][k])
            assert touching == bool((taxels[0] > 0).any()), "the contact label must agree with depth > 0"
            if touching:
                assert wrench[2] > 0, "in contact the pad is pressed: positive normal force (+z into the pad)"
                np.testing.assert_allclose(wrench[2], env.pads[k].normal_force, rtol=1e-5, atol=1e-6)
            else:  # noise and drift off: exactly the documented baseline (zeros), wrench exactly zero
                np.testing.assert_array_equal(taxels, ref[s])
                np.testing.assert_array_equal(wrench, ref[w])
            seen[touching] += 1
        obs, _, term, trunc, info = env.step(expert.act(obs))
        if term or trunc:
            break
    assert info["is_success"], f"{task} expert failed in the taxel form: {info['failure']}"
    assert seen[True] > 5, "the pads never touched: the test would not tell contact from baseline"
    assert env.render().shape == (256, 256, 3)
    env.close()


def test_taxel_noise_is_the_rgb_noise_in_mm_and_off_contact_reads_baseline_plus_noise():
    env = make("LiftBottle-v0", tactile_format="taxels", tactile_noise_std=2.0, tactile_drift_std=0.0)
    obs, info = env.reset(seed=1)
    assert not info["contact"].any()  # LiftBottle starts out of contact
    frames = [obs["tactile.tactile_left"]]
    for _ in range(5):
        obs, *_, info = env.step(np.concatenate([obs["agent_pos"][:4], [-0.5]]).astype(np.float32))
        assert not info["contact"].any() and not obs["tactile.wrench_left"].any()
        frames.append(obs["tactile.tactile_left"])
    noise = np.stack(frames)
    assert abs(noise.mean()) < 0.005
    assert noise.std() == pytest.approx(2.0 * TAXEL_MM_PER_LEVEL, rel=0.1)  # 2 levels = 0.067 mm


def test_taxel_depth_and_rgb_image_come_from_the_same_reading():
    """Same seed, same actions: the same physics and contact; the taxel depth is the reading the RGB renderer
    shades, and a pad's depth is zero everywhere exactly when its RGB image equals the reference (up to the
    constant illumination offset, noise and drift off)."""
    rgb, tax = (
        make("PutBottleInShelf-v0", **QUIET),
        make("PutBottleInShelf-v0", tactile_format="taxels", **QUIET),
    )
    ref = rgb.tactile_reference()
    (o_rgb, i_rgb), (o_tax, i_tax) = rgb.reset(seed=2), tax.reset(seed=2)
    expert = rgb.task_spec.make_expert(7)
    touched = 0
    for _ in range(rgb.task_spec.max_episode_steps):
        assert {k: v for k, v in i_rgb.items() if k != "contact"} == {
            k: v for k, v in i_tax.items() if k != "contact"
        }
        np.testing.assert_array_equal(i_rgb["contact"], i_tax["contact"])
        np.testing.assert_array_equal(o_rgb["agent_pos"], o_tax["agent_pos"])
        np.testing.assert_array_equal(o_rgb["pixels"]["front"], o_tax["pixels"]["front"])
        for k, s in enumerate(SENSORS):
            depth = o_tax[f"tactile.{s}"][0]
            np.testing.assert_array_equal(depth, (rgb.pads[k].depth * 1000.0).astype(np.float32))
            changed = np.abs(o_rgb["pixels"][s].astype(int) - ref[s].astype(int)).max() > 2
            assert changed == bool(depth.any())
            touched += changed
        action = expert.act(o_rgb)
        (o_rgb, _, term, _, i_rgb), (o_tax, *_, i_tax) = rgb.step(action), tax.step(action)
        if term:
            break
    assert i_rgb["is_success"] and i_tax["is_success"] and touched > 5


def test_lerobot_vector_env_batch_has_observation_tactile_keys():
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    cfg = make_env_config("caat_tactile", task="InsertTube-v0", tactile_format="taxels", **SMALL)
    assert cfg.gym_kwargs["tactile_format"] == "taxels"
    feats = env_to_policy_features(cfg)
    assert set(feats) == {
        "action",
        "observation.state",
        "observation.images.front",
        *(f"observation.tactile.{k}" for k in (*SENSORS, *WRENCHES)),
    }
    assert feats["observation.tactile.tactile_left"].shape == (3, *GRID)
    assert feats["observation.tactile.wrench_right"].shape == (6,)
    vec = make_env(cfg, n_envs=2)["caat_tactile"][0]
    try:
        obs, _ = vec.reset(seed=[0, 1])
        obs, *_ = vec.step(np.stack([np.concatenate([obs["agent_pos"][i][:4], [0.2]]) for i in range(2)]))
        batch = preprocess_observation(obs)
        assert batch["observation.tactile.tactile_left"].shape == (2, 3, *GRID)
        assert batch["observation.tactile.tactile_right"].dtype.is_floating_point
        assert batch["observation.tactile.wrench_left"].shape == (2, 6)
        assert batch["observation.tactile.wrench_left"][:, 2].min() > 0  # InsertTube starts in contact
        assert batch["observation.images.front"].shape == (2, 3, 32, 32)
        assert not any(k.startswith("observation.images.tactile") for k in batch)
        assert set(batch) >= set(feats) - {"action"}
        assert vec.call("render")[0].shape == (256, 384, 3)  # camera + the depth-map panel
    finally:
        vec.close()


def test_collect_console_script_records_the_taxel_form(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_caat.envs import collection as C
    from lerobot_caat.envs.configuration_caat_tactile import CaatTactileEnvConfig

    root = tmp_path / "ds"
    exe = BIN / "lerobot-caat-collect"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "lerobot_caat.scripts.collect"]
    args = [f"--env.{k}={v}" for k, v in SMALL.items()]
    args += ["--env.task=InsertTube-v0", "--env.tactile_format=taxels", "--num_episodes=2", "--num_workers=1"]
    args += ["--dataset.repo_id=local/taxels", f"--dataset.root={root}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    out = subprocess.run([*cmd, *args], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]

    ds = LeRobotDataset("local/taxels", root=root)
    assert ds.meta.total_episodes == 2
    feats = ds.meta.features
    assert not any(k.startswith("observation.images.tactile") for k in feats)
    for s in SENSORS:
        f = feats[f"observation.tactile.{s}"]
        assert (f["dtype"], tuple(f["shape"]), f["names"]) == (
            "float32",
            (3, *GRID),
            ["channels", "rows", "cols"],
        )
    for w in WRENCHES:
        f = feats[f"observation.tactile.{w}"]
        assert (f["dtype"], tuple(f["shape"])) == ("float32", (6,))
        assert f["names"] == ["fx", "fy", "fz", "tx", "ty", "tz"]
    frames = [ds[i] for i in range(len(ds))]
    for item in frames:
        assert item["observation.tactile.tactile_left"].shape == (3, *GRID)
        for k, w in enumerate(WRENCHES):
            assert bool(item["observation.contact"][k]) == bool(item[f"observation.tactile.{w}"].any())
    assert max(float(f["observation.tactile.tactile_left"][0].max()) for f in frames) > 0.5  # mm, in contact
    for name in (*SENSORS, *WRENCHES):
        baseline = np.load(root / "meta" / "tactile_reference" / f"{name}.npy")
        assert not baseline.any() and baseline.shape == tuple(feats[f"observation.tactile.{name}"]["shape"])
    assert json.loads((root / C.COLLECT_RECORD).read_text())["env"]["tactile_format"] == "taxels"

    # The other form is refused on this dataset, naming the setting.
    rgb_env = CaatTactileEnvConfig(task="InsertTube-v0", **SMALL)
    rgb_cfg = C.CollectConfig(
        env=rgb_env, dataset=C.CollectDatasetConfig(repo_id="local/taxels", root=str(root))
    )
    rgb_cfg.num_episodes = 2
    with pytest.raises(FileExistsError, match=r"env\.tactile_format was 'taxels', now 'rgb'"):
        C.existing_dataset_is_complete(rgb_cfg, root)
    # The RGB form keeps its features and its record (no tactile_format key: older collections still match).
    assert "tactile_format" not in C._collection_record(rgb_cfg)["env"]
    rgb_feats = C.dataset_features(rgb_env, video=False)
    assert list(rgb_feats) == [
        "observation.images.front",
        "observation.images.tactile_left",
        "observation.images.tactile_right",
        "observation.state",
        "action",
        "observation.contact",
    ]
    assert rgb_feats["observation.images.tactile_left"] == {
        "dtype": "image",
        "shape": (16, 16, 3),
        "names": ["height", "width", "channels"],
    }
