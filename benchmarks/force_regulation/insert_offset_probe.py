"""Is InsertTube-v0's hidden variable in the first frame? A held-out ridge probe of the tube's in-hand offset.

InsertTube-v0 starts with the tube in the hand at a random offset from the hand's centre (uniform in +-8 mm
along x); the expert carries the sensed tube, not the hand, above the hole, and jams beyond 3.5 mm of
error. This probe asks whether the first frame of each tactile form, and of the camera, holds that offset:
one ridge probe per input (``analysis.probe_predict``, the penalty chosen on held-out training rows), on
env resets only (nothing is trained or rolled out).

    python benchmarks/force_regulation/insert_offset_probe.py --episodes 300 --seed 300000

Seeds 300000+ are used by no grid (collections from 0, comparisons from 100000, validation from 200000,
the force-regulation demos from 500000).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from analysis import probe_predict, r2  # noqa: E402

from lerobot_caat.envs.constants import CAMERAS, TACTILE_OBS_GROUP, TACTILE_SENSORS  # noqa: E402

TASK = "InsertTube-v0"
FORMS = ("rgb", "taxels")


def first_frames(tactile_format: str, seeds: range) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per input ("touch", "camera"): (episodes, features) of each reset's first observation, flattened; and
    each episode's signed in-hand offset in mm."""
    from lerobot_caat.envs.collection import _make_env
    from lerobot_caat.envs.configuration_caat_tactile import CaatTactileEnvConfig

    env = _make_env(CaatTactileEnvConfig(task=TASK, tactile_format=tactile_format))
    touch, camera, offsets = [], [], []
    for seed in tqdm(seeds, desc=f"{tactile_format} resets", leave=False):
        obs, _ = env.reset(seed=seed)
        if tactile_format == "rgb":
            arrays = [obs["pixels"][s] for s in TACTILE_SENSORS]
        else:
            arrays = [obs[f"{TACTILE_OBS_GROUP}.{s}"] for s in TACTILE_SENSORS]
        touch.append(np.concatenate([np.asarray(a, np.float64).ravel() for a in arrays]))
        camera.append(np.concatenate([np.asarray(obs["pixels"][c], np.float64).ravel() for c in CAMERAS]))
        offsets.append(1000.0 * env.task_spec.offset)
    env.close()
    return {"touch": np.stack(touch), "camera": np.stack(camera)}, np.asarray(offsets)


def held_out(features: np.ndarray, target: np.ndarray, n_train: int) -> tuple[float, float]:
    """(R^2, RMSE) of a ridge probe trained on the first ``n_train`` episodes, on the rest."""
    pred = probe_predict([features[:n_train]], target[:n_train], [features[n_train:]])
    test = target[n_train:]
    return float(r2(test, pred)), float(np.sqrt(np.mean((pred - test) ** 2)))


def probe_rows(episodes: int, seed: int, train_fraction: float) -> list[dict]:
    seeds = range(seed, seed + episodes)
    n_train = int(train_fraction * episodes)
    if not 2 <= n_train <= episodes - 2:
        raise ValueError(
            f"--train_fraction={train_fraction} of --episodes={episodes} leaves {n_train} training and "
            f"{episodes - n_train} test episodes; both need at least 2."
        )
    rows = []
    for form in FORMS:
        inputs, offsets = first_frames(form, seeds)
        for name, features in inputs.items():
            if name == "camera" and form != FORMS[0]:
                continue  # the camera is the same in both forms
            score, rmse = held_out(features, offsets, n_train)
            label = "camera" if name == "camera" else f"touch, {form}"
            rows.append({"input": label, "r2": score, "rmse_mm": rmse, "offset_sd_mm": float(offsets.std())})
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=300, help="env resets per form")
    ap.add_argument("--seed", type=int, default=300000, help="first env seed (held out from every grid)")
    ap.add_argument("--train_fraction", type=float, default=0.7, help="the first episodes the probe fits")
    args = ap.parse_args(argv)
    start = time.perf_counter()
    rows = probe_rows(args.episodes, args.seed, args.train_fraction)
    n_test = args.episodes - int(args.train_fraction * args.episodes)
    print(f"{TASK}: in-hand offset from the first frame, ridge probe, {n_test} held-out episodes")
    print("| input | held-out R^2 | RMSE (mm) | offset SD (mm) |\n|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['input']} | {r['r2']:.3f} | {r['rmse_mm']:.2f} | {r['offset_sd_mm']:.2f} |")
    print(f"({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
