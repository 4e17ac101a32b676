"""See what a CAAT policy attends to: attention heatmap videos, a Fig. 5 style frame strip, modality-mass plots.

Examples::

    # env episodes (LeRobot's rollout, as lerobot-eval runs them)
    lerobot-caat-viz --policy.path=outputs/train/caat_act/checkpoints/last/pretrained_model \\
        --env.type=caat_tactile --env.task=InsertTube-v0 --episodes=2 --seed=300000 --output_dir=outputs/viz/insert
    # a recorded episode replayed through the policy
    lerobot-caat-viz --policy.path=... --dataset.repo_id=local/lift_bottle --dataset.root=outputs/data/lift_bottle \\
        --episode=3 --output_dir=outputs/viz/lift_ep3

Per episode it writes ``<output_dir>/<episode>/``: ``attention.mp4``, ``frames.png``, ``modality_mass.png``
and ``steps.json`` (see docs/visualisation.md); ``<output_dir>/index.json`` lists the episodes.
"""

# No `from __future__ import annotations`: draccus reads the real field types.
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_caat.envs._gl import configure_mujoco_gl

configure_mujoco_gl()

from lerobot.configs import parser  # noqa: E402
from lerobot.configs.policies import PreTrainedConfig  # noqa: E402
from lerobot.envs.configs import EnvConfig  # noqa: E402

import lerobot_caat  # noqa: E402, F401  (registers the CAAT policy and env types)

logger = logging.getLogger(__name__)

# caat_tactile's action names (lerobot-caat-collect writes the same into its datasets).
CAAT_TACTILE_ACTION_NAMES = ["x", "y", "z", "yaw", "grip"]


def load_policy_config(path: str | Path, cli_overrides: list[str] | None = None) -> PreTrainedConfig:
    """The checkpoint's config with ``pretrained_path`` set (what ``--policy.path`` gives)."""
    config = PreTrainedConfig.from_pretrained(str(path), cli_overrides=cli_overrides or [])
    config.pretrained_path = Path(path)
    return config


@dataclass
class VizDatasetConfig:
    # A recorded LeRobot dataset to replay (mutually exclusive with --env.type).
    repo_id: str | None = None
    root: str | None = None


@dataclass
class VizConfig:
    # --policy.path=<checkpoint folder> (a `pretrained_model` folder of lerobot-train).
    policy: PreTrainedConfig | None = None
    # --env.type=caat_tactile --env.task=...: run env episodes.
    env: EnvConfig | None = None
    # --dataset.repo_id=... --dataset.root=...: replay recorded episode --episode.
    dataset: VizDatasetConfig = field(default_factory=VizDatasetConfig)
    # Recorded episode to replay (with --dataset.*).
    episode: int = 0
    # Number of env episodes, with env seeds seed, seed + 1, ...
    episodes: int = 1
    # First env seed (also seeds torch). Pick seeds disjoint from training/evaluation ones (>= 300000).
    seed: int = 300000
    output_dir: str = "outputs/viz"
    # Readout layer to show: "mean" (average over layers) or an index (-1: last layer).
    layer: str = "mean"
    # Heat colour scale: "panel" (each image's colours span its own smallest..largest token weight, printed
    # on it, so the pattern within every image is visible, with the share of attention it gets) or "frame"
    # (one scale from 0 to the largest token weight of the step for every image).
    heatmap_norm: str = "panel"
    # Upsampling of the token grid onto the image: "bilinear" or "nearest" (token cells as blocks).
    interpolation: str = "bilinear"
    # Height in pixels of every image panel in the video and the strip.
    panel_size: int = 256
    # Steps shown in frames.png; None: before, just before, at and during the first contact.
    strip_steps: list[int] | None = None
    # Action dimension plotted as the grip command; None: the action named "grip" (caat_tactile, datasets
    # of lerobot-caat-collect), else not plotted.
    grip_action_index: int | None = None
    # --output_dir of other runs on the same episodes (e.g. a concat checkpoint, same --seed): each episode
    # also gets modality_mass_compare.png, its modality-mass plot above theirs for the same episode.
    compare_with: list[str] | None = None
    # Observation key renames, as lerobot-eval's --rename_map.
    rename_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # As lerobot-eval: parse --policy.path again to load the checkpoint's config.
        policy_path = parser.get_path_arg("policy")
        if policy_path:
            self.policy = load_policy_config(policy_path, parser.get_cli_overrides("policy") or [])
        if self.policy is None:
            raise ValueError("--policy.path=<checkpoint folder> is required.")
        if (self.env is None) == (self.dataset.repo_id is None):
            raise ValueError(
                "give either --env.type=caat_tactile --env.task=... (env episodes) or --dataset.repo_id=... "
                "--episode=N (a recorded episode), not both and not neither."
            )
        from lerobot_caat.viz.overlay import INTERPOLATIONS
        from lerobot_caat.viz.video import HEATMAP_NORMS

        if self.heatmap_norm not in HEATMAP_NORMS:
            raise ValueError(
                f"--heatmap_norm={self.heatmap_norm!r} is invalid: expected one of {list(HEATMAP_NORMS)}."
            )
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(
                f"--interpolation={self.interpolation!r} is invalid: expected one of {list(INTERPOLATIONS)}."
            )
        if self.episodes < 1:
            raise ValueError(f"--episodes={self.episodes} is invalid: expected >= 1.")
        if self.layer != "mean":
            try:
                int(self.layer)
            except ValueError:
                raise ValueError(
                    f"--layer={self.layer!r} is invalid: expected 'mean' or a layer index."
                ) from None

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


def _layer(cfg: VizConfig) -> int | str:
    return "mean" if cfg.layer == "mean" else int(cfg.layer)


def _grip_index(cfg: VizConfig, action_names: list[str] | None) -> int | None:
    if cfg.grip_action_index is not None:
        return cfg.grip_action_index
    for i, name in enumerate(action_names or []):
        if "grip" in str(name):
            return i
    return None


def _processors(cfg: VizConfig, policy):
    from lerobot.policies.factory import make_pre_post_processors

    overrides = {
        "device_processor": {"device": str(policy.config.device)},
        "rename_observations_processor": {"rename_map": cfg.rename_map},
    }
    return make_pre_post_processors(
        policy_cfg=cfg.policy,
        pretrained_path=str(cfg.policy.pretrained_path),
        preprocessor_overrides=overrides,
    )


def _renamed(keys, rename_map: dict[str, str]) -> set[str]:
    return {rename_map.get(k, k) for k in keys}


def run_viz(cfg: VizConfig) -> list[dict]:
    """Visualise every requested episode; returns one entry per episode (its source and output paths)."""
    from lerobot.policies.factory import make_policy
    from lerobot.utils.random_utils import set_seed
    from tqdm import tqdm

    from lerobot_caat.viz.plots import plot_mass_comparison
    from lerobot_caat.viz.report import episode_numbers, write_episode
    from lerobot_caat.viz.rollout import check_keys, run_dataset_episode, run_env_episode
    from lerobot_caat.viz.tokens import check_supported

    config, checkpoint = cfg.policy, str(cfg.policy.pretrained_path)
    check_supported(config)
    episode_names = (
        [f"seed_{cfg.seed + i}" for i in range(cfg.episodes)]
        if cfg.env is not None
        else [f"episode_{cfg.episode}"]
    )
    for other in cfg.compare_with or []:  # before any episode runs
        for name in episode_names:
            if not (Path(other) / name / "steps.json").is_file():
                raise FileNotFoundError(
                    f"--compare_with: {Path(other) / name / 'steps.json'} does not exist (run that checkpoint on "
                    "the same episodes first)."
                )
    set_seed(cfg.seed)
    out_root = Path(cfg.output_dir)
    layer = _layer(cfg)
    entries = []

    def render(trace, policy, name: str, task: str | None, fps: int, grip: int | None) -> None:
        numbers = episode_numbers(trace, policy, checkpoint, task, cfg.layer, grip)
        paths = write_episode(
            out_root / name,
            trace,
            numbers,
            fps,
            cfg.panel_size,
            cfg.heatmap_norm,
            cfg.interpolation,
            cfg.strip_steps,
            progress=lambda it: tqdm(it, desc=f"{name}: video frames", leave=False),
        )
        if cfg.compare_with:
            runs = {f"this run ({numbers['fusion']})": numbers}
            for other in cfg.compare_with:
                path = Path(other) / name / "steps.json"
                theirs = json.loads(path.read_text())
                runs[f"{theirs['fusion']} ({Path(other).name})"] = theirs
            paths["compare"] = out_root / name / "modality_mass_compare.png"
            plot_mass_comparison(runs, paths["compare"])
        entries.append(
            {
                "episode": name,
                "source": trace.source,
                "n_steps": len(trace),
                **{k: str(v) for k, v in paths.items()},
            }
        )
        logger.info("%s: %d steps -> %s", name, len(trace), out_root / name)

    if cfg.env is not None:
        from lerobot.envs.factory import make_env, make_env_pre_post_processors
        from lerobot.envs.utils import close_envs, env_to_policy_features

        env_keys = _renamed(env_to_policy_features(cfg.env), cfg.rename_map)
        check_keys(env_keys, config, f"--env.type={cfg.env.type} (task {getattr(cfg.env, 'task', None)})")
        policy = make_policy(cfg.policy, env_cfg=cfg.env, rename_map=cfg.rename_map)
        policy.eval()
        preprocessor, postprocessor = _processors(cfg, policy)
        env_preprocessor, env_postprocessor = make_env_pre_post_processors(
            env_cfg=cfg.env, policy_cfg=cfg.policy
        )
        envs = make_env(cfg.env, n_envs=1)
        vec_env = next(iter(next(iter(envs.values())).values()))
        names = CAAT_TACTILE_ACTION_NAMES if cfg.env.type == "caat_tactile" else None
        grip = _grip_index(cfg, names)
        try:
            for i in tqdm(range(cfg.episodes), desc="episodes"):
                seed = cfg.seed + i
                trace = run_env_episode(
                    vec_env,
                    policy,
                    preprocessor,
                    postprocessor,
                    env_preprocessor,
                    env_postprocessor,
                    seed,
                    layer,
                )
                render(trace, policy, f"seed_{seed}", getattr(cfg.env, "task", None), cfg.env.fps, grip)
        finally:
            close_envs(envs)
    else:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

        meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=cfg.dataset.root)
        check_keys(
            _renamed(meta.features, cfg.rename_map),
            config,
            f"dataset {cfg.dataset.repo_id}",
            " Record them, or map the dataset's keys with --rename_map.",
        )
        if not 0 <= cfg.episode < meta.total_episodes:
            raise ValueError(
                f"--episode={cfg.episode} is out of range: the dataset has {meta.total_episodes} episodes."
            )
        policy = make_policy(cfg.policy, ds_meta=meta, rename_map=cfg.rename_map)
        policy.eval()
        preprocessor, postprocessor = _processors(cfg, policy)
        dataset = LeRobotDataset(cfg.dataset.repo_id, root=cfg.dataset.root, episodes=[cfg.episode])
        contact_key = config.contact_label_key if config.contact_label_key in meta.features else None
        grip = _grip_index(cfg, meta.features.get("action", {}).get("names"))
        for _ in tqdm(range(1), desc="episodes"):
            trace = run_dataset_episode(
                dataset, cfg.episode, policy, preprocessor, postprocessor, layer, contact_key
            )
            task = dataset[0].get("task")
            render(trace, policy, f"episode_{cfg.episode}", task, meta.fps, grip)
    out_root.mkdir(parents=True, exist_ok=True)
    (out_root / "index.json").write_text(json.dumps(entries, indent=1))
    return entries


@parser.wrap()
def viz_main(cfg: VizConfig) -> list[dict]:
    from lerobot.utils.utils import init_logging

    init_logging()
    return run_viz(cfg)


def main() -> None:
    viz_main()


if __name__ == "__main__":
    main()
