"""Stock ``lerobot-record`` and ``lerobot-rollout`` with the ``caat_tactile_sim`` robot, end to end.

record (expert teleoperator; interrupted, then ``--resume=true``) -> ``lerobot-train`` (caat_act,
caat_diffusion, caat_pi0 at their tiny sizes) -> ``lerobot-rollout`` (base, episodic with recording; sync,
and rtc for caat_pi0). Where the no-contact reference is taken is read inside the real CLI process: a spy on
:class:`~lerobot_caat.tactile.reference.CapturedReference` logs each capture with the robot's state
(:data:`REFERENCE_SPY`); everything else is the real console script.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from caat_pi0_test_utils import tiny_cli_args
from caat_test_utils import (
    CLI_ENV,
    TINY_ACT_ARGS,
    TINY_CAAT,
    TINY_DIFFUSION,
    check_cli,
    collect_lift_demos_in_process,
    lerobot_train_args,
    run_cli,
    run_clis_concurrently,
)

import lerobot_caat  # noqa: F401
from lerobot_caat.cli_args import cli_flags
from lerobot_caat.robots.caat_tactile_sim.task_episodes import read_outcomes

INSTRUMENTED_CLI = Path(__file__).resolve().parent / "instrumented_cli.py"

TASK = "lift the bottle"
FPS = 20  # the sim's control rate
# The tiny robot of these tests (the sizes of the tiny policies: 32x32 camera, 16x16 tactile).
ROBOT_ARGS = [
    "--robot.type=caat_tactile_sim",
    "--robot.task=LiftBottle-v0",
    "--robot.observation_height=32",
    "--robot.observation_width=32",
    "--robot.tactile_height=16",
    "--robot.tactile_width=16",
]
# Short task episodes, so that a few seconds of rollout end some (timeouts) and restart the task.
ROLLOUT_EPISODE_STEPS = 8

# Runs a console script in this process with CapturedReference.get wrapped: each first-frame capture appends
# the robot's state at that moment (and a hash of its raw tactile image) to $CAAT_REFERENCE_LOG.
REFERENCE_SPY = r"""
import hashlib, json, os, sys
from importlib.metadata import entry_points

import lerobot_caat
from lerobot_caat.tactile import reference
from lerobot_caat.robots.caat_tactile_sim import connected_robot

get = reference.CapturedReference.get

def spy(self, tactile):
    fresh = self.frames is None or self.frames.shape[0] != tactile.shape[0]
    frames = get(self, tactile)
    if fresh:
        robot = connected_robot()
        record = {
            "total_steps": robot.total_steps,
            "episode": robot.episode_index,
            "episode_steps": robot.episode_steps,
            "contact": robot.last_info["contact"].tolist(),
            "tactile_left": hashlib.sha256(robot.get_observation()["tactile_left"].tobytes()).hexdigest(),
            "reference_sum": float(frames.double().sum()),
        }
        with open(os.environ["CAAT_REFERENCE_LOG"], "a") as f:
            f.write(json.dumps(record) + "\n")
    return frames

reference.CapturedReference.get = spy
sys.argv = sys.argv[1:]
(script,) = [e for e in entry_points(group="console_scripts") if e.name == sys.argv[0]]
sys.exit(script.load()())
"""


def run_with_reference_spy(
    name: str, log: Path, *args: str, timeout: int = 600
) -> subprocess.CompletedProcess:
    """``name`` (a console script) with :data:`REFERENCE_SPY`; fails with its output if it fails."""
    env = {**os.environ, **CLI_ENV, "CAAT_REFERENCE_LOG": str(log)}
    proc = subprocess.run(
        [sys.executable, "-c", REFERENCE_SPY, name, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        check=False,
    )
    return check_cli(name, proc)


def captures(log: Path) -> list[dict]:
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


def record_args(root: Path, episodes: int, outcomes: Path, *extra: str) -> list[str]:
    return [
        *ROBOT_ARGS,
        "--robot.episode_length=60",
        f"--robot.outcomes_path={outcomes}",
        "--teleop.type=caat_tactile_expert",
        "--dataset.repo_id=local/sim_lift",
        f"--dataset.root={root}",
        f"--dataset.num_episodes={episodes}",
        # long enough for the expert to reach the bottle (about 30 steps): training needs contact frames
        "--dataset.episode_time_s=3",
        "--dataset.reset_time_s=0",
        f"--dataset.fps={FPS}",
        f"--dataset.single_task={TASK}",
        "--dataset.video=false",
        "--dataset.push_to_hub=false",
        "--play_sounds=false",
        *extra,
    ]


def rollout_args(checkpoint: Path, outcomes: Path, *extra: str) -> list[str]:
    return [
        f"--policy.path={checkpoint}",
        *ROBOT_ARGS,
        f"--robot.episode_length={ROLLOUT_EPISODE_STEPS}",
        f"--robot.outcomes_path={outcomes}",
        f"--fps={FPS}",
        f"--task={TASK}",
        "--return_to_initial_position=false",
        "--play_sounds=false",
        *extra,
    ]


def episodic_args(root: Path, episodes: int = 2, video: bool = False) -> list[str]:
    """Episodic recording flags; ``video``: LeRobot's default video storage (h264: the default libsvtav1
    encoder crashed on these tiny frames)."""
    return [
        "--strategy.type=episodic",
        f"--dataset.repo_id=local/rollout_{root.name}",
        f"--dataset.root={root}",
        f"--dataset.num_episodes={episodes}",
        "--dataset.episode_time_s=0.6",
        "--dataset.reset_time_s=0",
        f"--dataset.fps={FPS}",
        *(["--dataset.rgb_encoder.vcodec=h264"] if video else ["--dataset.video=false"]),
        "--dataset.push_to_hub=false",
    ]


def load_dataset(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/x", root=root)


def first_frame_hash(dataset, episode: int, key: str = "observation.images.tactile_left") -> str:
    start = int(dataset.meta.episodes["dataset_from_index"][episode])
    image = (dataset[start][key] * 255).round().byte().permute(1, 2, 0).contiguous().numpy()
    return hashlib.sha256(image.tobytes()).hexdigest()


# ------------------------------------------------------------------------------------------------
# Recording
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> dict:
    """A lerobot-record session interrupted (SIGINT) during its second episode, then resumed with
    ``--resume=true`` for one more episode (new robot seeds): the dataset every later test uses."""
    folder = tmp_path_factory.mktemp("record")
    root, outcomes, log = folder / "sim_lift", folder / "outcomes.jsonl", folder / "first_session.log"
    # The real lerobot-record, interrupted by a real SIGINT 5 frames into its second episode
    # (tests/instrumented_cli.py): polling the log from here for "Recording episode 1" missed the 3-s
    # episode on a loaded machine (2026-12-25) and the session recorded all 3.
    env = {**os.environ, **CLI_ENV, "SIGINT_IN_EPISODE": "1"}
    with log.open("w") as out:
        subprocess.run(
            [sys.executable, str(INSTRUMENTED_CLI), "lerobot-record", *record_args(root, 3, outcomes)],
            stdout=out,
            stderr=out,
            env=env,
            timeout=400,
            check=False,
        )
    assert "KeyboardInterrupt" in log.read_text(), log.read_text()[-6000:]  # stopped by the signal
    interrupted = load_dataset(root).meta.total_episodes
    run_cli("lerobot-record", *record_args(root, 1, outcomes, "--resume=true", "--robot.seed=100"))
    return {"root": root, "interrupted_episodes": interrupted, "outcomes": outcomes, "log": log}


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> Path:
    """One episode of the same task at the same sizes from lerobot-caat-collect's collector."""
    root = tmp_path_factory.mktemp("collect") / "lift"
    collect_lift_demos_in_process(root, episodes=1)
    return root


def test_interrupted_recording_resumes(recording):
    assert recording["interrupted_episodes"] == 1, recording["log"].read_text()[-4000:]
    dataset = load_dataset(recording["root"])
    assert dataset.meta.total_episodes == 2
    assert dataset.meta.robot_type == "caat_tactile_sim" and dataset.fps == FPS
    starts = [int(i) for i in dataset.meta.episodes["dataset_from_index"]]
    assert (np.diff([*starts, dataset.num_frames]) > 0).all()
    # The resumed session restarted the task from its own seeds (--robot.seed=100).
    seeds = [o.seed for o in read_outcomes(recording["outcomes"])]
    assert seeds[0] == 0 and 100 in seeds


def test_recorded_features_match_the_collector(recording, collected):
    """Same keys (the collector also records observation.contact), shapes, dtypes and fps; state and action
    names differ only by LeRobot's `<joint>.pos` convention; the first frames of seed 0 are identical."""
    rec, col = load_dataset(recording["root"]), load_dataset(collected)
    rec_f = {k: v for k, v in rec.meta.features.items() if k.startswith(("observation", "action"))}
    col_f = {k: v for k, v in col.meta.features.items() if k.startswith(("observation", "action"))}
    assert set(col_f) - set(rec_f) == {"observation.contact"} and set(rec_f) <= set(col_f)
    for key, feature in rec_f.items():
        assert tuple(feature["shape"]) == tuple(col_f[key]["shape"]), key
        assert feature["dtype"] == col_f[key]["dtype"], key
    assert rec.fps == col.fps == FPS
    collector_names = {"grip_command": "grip"}
    assert rec_f["observation.state"]["names"] == [
        f"{collector_names.get(n, n)}.pos" for n in col_f["observation.state"]["names"]
    ]
    assert rec_f["action"]["names"] == [f"{n}.pos" for n in col_f["action"]["names"]]
    # Robot seed 0 and the collector's first attempt (env seed 0) reset identically.
    for key in ("observation.images.front", "observation.images.tactile_left", "observation.state"):
        np.testing.assert_array_equal(rec[0][key].numpy(), col[0][key].numpy(), err_msg=key)


# ------------------------------------------------------------------------------------------------
# Training on the recording
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def references(tmp_path_factory) -> list[str]:
    """The sim robot's no-contact reference images, written the way --robot.tactile_reference_dir does."""
    from lerobot.robots import make_robot_from_config

    from lerobot_caat.robots.caat_tactile_sim import CaatTactileSimConfig

    folder = tmp_path_factory.mktemp("reference")
    robot = make_robot_from_config(
        CaatTactileSimConfig(
            observation_height=32,
            observation_width=32,
            tactile_height=16,
            tactile_width=16,
            tactile_reference_dir=str(folder),
        )
    )
    robot.connect()
    robot.disconnect()
    return [str(folder / f"{s}.png") for s in ("tactile_left", "tactile_right")]


@pytest.fixture(scope="module")
def checkpoints(recording, tokenizer, references, tmp_path_factory) -> dict[str, Path]:
    """2-step lerobot-train runs on the recording, started together: each backbone, and caat_act with image
    references."""
    dataset = ("local/sim_lift", recording["root"])
    common = ["--dataset.use_imagenet_stats=false", "--seed=1"]
    runs = {
        "caat_act": ("caat_act", [*TINY_ACT_ARGS]),
        "caat_diffusion": ("caat_diffusion", cli_flags("policy", {**TINY_DIFFUSION, **TINY_CAAT})),
        "caat_pi0": ("caat_pi0", tiny_cli_args(tokenizer)),
        "caat_act_image_reference": (
            "caat_act",
            [
                *TINY_ACT_ARGS,
                "--policy.reference_mode=image",
                f"--policy.reference_images=[{','.join(references)}]",
            ],
        ),
    }
    outs = {name: tmp_path_factory.mktemp(name) / "run" for name in runs}
    run_clis_concurrently(
        "lerobot-train",
        [
            lerobot_train_args(kind, dataset, outs[name], *args, *common)
            for name, (kind, args) in runs.items()
        ],
    )
    return {name: out / "checkpoints" / "000002" / "pretrained_model" for name, out in outs.items()}


def test_trained_on_the_recording(checkpoints):
    for name, checkpoint in checkpoints.items():
        config = json.loads((checkpoint / "config.json").read_text())
        assert sorted(config["tactile_features"]) == [
            "observation.images.tactile_left",
            "observation.images.tactile_right",
        ], name
        assert config["input_features"]["observation.state"]["shape"] == [7], name


# ------------------------------------------------------------------------------------------------
# Rollout
# ------------------------------------------------------------------------------------------------
def test_rollout_base_takes_one_reference_for_the_whole_run(checkpoints, tmp_path):
    """base resets the policy once: one capture at the first observation, however many task episodes."""
    log, outcomes = tmp_path / "captures.jsonl", tmp_path / "outcomes.jsonl"
    run_with_reference_spy(
        "lerobot-rollout",
        log,
        "--strategy.type=base",
        "--duration=3",
        *rollout_args(checkpoints["caat_act"], outcomes),
    )
    ended = [o for o in read_outcomes(outcomes) if o.end != "interrupted"]
    assert len(ended) >= 1 and all(o.steps <= ROLLOUT_EPISODE_STEPS for o in ended)  # ended, restarted
    (capture,) = captures(log)
    assert capture["total_steps"] == 0 and capture["contact"] == [0.0, 0.0]


@pytest.mark.parametrize("ensembled", [False, True])
def test_rollout_takes_policy_overrides_temporal_ensembling_plans_every_step(
    ensembled, checkpoints, tmp_path
):
    """``--policy.*`` next to ``--policy.path`` reach the policy lerobot-rollout builds: with ACT's temporal
    ensembling (docs/deploy.md recommends it for force tasks) every control step plans a new chunk; as trained,
    one chunk serves ``n_action_steps`` steps."""
    calls, outcomes = tmp_path / "calls.jsonl", tmp_path / "outcomes.jsonl"
    overrides = ["--policy.n_action_steps=1", "--policy.temporal_ensemble_coeff=0.01"] if ensembled else []
    with (tmp_path / "rollout.log").open("w") as out:
        proc = subprocess.run(
            [
                sys.executable,
                str(INSTRUMENTED_CLI),
                "lerobot-rollout",
                "--strategy.type=base",
                "--duration=2",
                *rollout_args(checkpoints["caat_act"], outcomes),
                *overrides,
            ],
            stdout=out,
            stderr=subprocess.STDOUT,
            env={**os.environ, **CLI_ENV, "ACT_CALLS_LOG": str(calls)},
            timeout=400,
            check=False,
        )
    assert proc.returncode == 0, (tmp_path / "rollout.log").read_text()[-6000:]
    records = [json.loads(line) for line in calls.read_text().splitlines()]
    steps = sum(r["call"] == "select_action" for r in records)
    chunks = sum(r["call"] == "predict_action_chunk" for r in records)
    configs = {(r["n_action_steps"], r["temporal_ensemble_coeff"]) for r in records}
    assert steps >= 10, records  # 2 s at 20 Hz, less start-up
    if ensembled:
        assert configs == {(1, 0.01)} and chunks == steps
    else:
        trained = json.loads((checkpoints["caat_act"] / "config.json").read_text())["n_action_steps"]
        assert configs == {(trained, None)} and trained > 1
        assert chunks == -(-steps // trained)  # one chunk per n_action_steps steps (the last one partly used)


@pytest.mark.parametrize("backbone", ["caat_act", "caat_diffusion", "caat_pi0"])
def test_rollout_episodic_records_and_each_episode_takes_its_own_reference(backbone, checkpoints, tmp_path):
    """episodic resets the policy per episode: each episode's reference is its own first observation, out of
    contact, and it is the first frame that episode recorded."""
    log, outcomes, root = tmp_path / "captures.jsonl", tmp_path / "outcomes.jsonl", tmp_path / "sim"
    video = backbone == "caat_pi0"  # one of them with LeRobot's default video storage
    run_with_reference_spy(
        "lerobot-rollout",
        log,
        *rollout_args(checkpoints[backbone], outcomes),
        *episodic_args(root, video=video),
    )
    dataset = load_dataset(root)
    assert dataset.meta.total_episodes == 2
    caps = captures(log)
    assert len(caps) == 2, caps
    assert caps[0]["total_steps"] == 0 and caps[1]["total_steps"] > 0
    assert all(c["contact"] == [0.0, 0.0] for c in caps)
    assert caps[0]["reference_sum"] != caps[1]["reference_sum"]  # its own frame (noise and drift differ)
    if not video:  # lossless storage: the recorded first frames are exactly the captured observations
        assert [c["tactile_left"] for c in caps] == [first_frame_hash(dataset, e) for e in (0, 1)]
    else:
        assert dataset.meta.features["observation.images.tactile_left"]["dtype"] == "video"
    assert read_outcomes(outcomes)  # the robot stepped and logged its task episodes


def test_rollout_starting_in_contact_first_frame_reference_is_touched_and_warned(checkpoints, tmp_path):
    """reference_mode=first_frame takes the first observation even in contact; the robot warns with the fix."""
    log, outcomes = tmp_path / "captures.jsonl", tmp_path / "outcomes.jsonl"
    proc = run_with_reference_spy(
        "lerobot-rollout",
        log,
        "--strategy.type=base",
        "--duration=1",
        *rollout_args(checkpoints["caat_act"], outcomes, "--robot.contact_at_start=true"),
    )
    (capture,) = captures(log)
    assert capture["contact"] == [1.0, 1.0]
    assert "task episodes start in contact" in proc.stderr and "--policy.reference_mode=image" in proc.stderr


def test_rollout_starting_in_contact_image_reference_is_never_the_first_frame(checkpoints, tmp_path):
    """reference_mode=image compares with the blank reference images: no first-frame capture at all."""
    log, outcomes = tmp_path / "captures.jsonl", tmp_path / "outcomes.jsonl"
    run_with_reference_spy(
        "lerobot-rollout",
        log,
        *rollout_args(checkpoints["caat_act_image_reference"], outcomes, "--robot.contact_at_start=true"),
        *episodic_args(tmp_path / "sim", episodes=1),
    )
    assert captures(log) == []
    assert load_dataset(tmp_path / "sim").meta.total_episodes == 1
    assert read_outcomes(outcomes)[0].started_in_contact


def test_rollout_rtc_caat_pi0_runs_with_its_reference_from_the_background_thread(checkpoints, tmp_path):
    """--inference.type=rtc: caat_pi0's chunks come from LeRobot's RTC thread (pi0's real-time chunking with
    the CAAT prefix); reset() at start makes that thread's first chunk take the reference."""
    log, outcomes = tmp_path / "captures.jsonl", tmp_path / "outcomes.jsonl"
    proc = run_with_reference_spy(
        "lerobot-rollout",
        log,
        "--strategy.type=base",
        "--duration=4",
        "--inference.type=rtc",
        "--inference.rtc.execution_horizon=2",
        "--inference.queue_threshold=2",
        *rollout_args(checkpoints["caat_pi0"], outcomes),
    )
    assert "RTC inference error" not in proc.stderr and "Fatal error in RTC thread" not in proc.stderr
    (capture,) = captures(log)
    assert capture["contact"] == [0.0, 0.0]
    assert sum(o.steps for o in read_outcomes(outcomes)) > 0  # the robot ran the thread's actions


def test_rollout_rtc_is_refused_for_caat_act_by_lerobot(checkpoints, tmp_path):
    """caat_act predicts whole chunks without RTC's inpainting: LeRobot refuses rtc before the robot moves."""
    args = rollout_args(checkpoints["caat_act"], tmp_path / "outcomes.jsonl")
    proc = run_cli(
        "lerobot-rollout", "--strategy.type=base", "--duration=1", "--inference.type=rtc", *args, fails=True
    )
    assert "RTC inference is not supported by policy type 'caat_act'" in proc.stderr
    assert not (tmp_path / "outcomes.jsonl").exists()
