"""lerobot-caat-import-univtac on synthetic episode HDF5 files with UniVTAC's layout, then lerobot-train."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from caat_test_utils import TINY_ACT_ARGS, lerobot_train, run_cli

h5py = pytest.importorskip("h5py")

CAM, TAC, JOINTS, EE, MARKERS = 32, 16, 8, 7, 9
THRESHOLD = 1e-4
# (frames, starts in contact) per episode: episode 1 starts pressed, as UniVTAC's Insert Tube does.
EPISODES = [(9, False), (7, True), (8, False)]


def _press(t: int, n: int, start_in_contact: bool, side: int) -> float:
    """Press depth in metres: 0 off contact, 0.2-1 mm pressed; the right pad touches one frame later."""
    pressed = start_in_contact or t >= n // 2 + side
    return 2e-4 + 1e-4 * t if pressed else 0.0


def write_univtac_episode(path: Path, n: int, start_in_contact: bool, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    arrays: dict[str, np.ndarray] = {
        "observation/head/rgb": rng.integers(0, 255, (n, CAM, CAM, 3), dtype=np.uint8),
        "observation/wrist/rgb": rng.integers(0, 255, (n, CAM, CAM, 3), dtype=np.uint8),
        "embodiment/joint": rng.normal(size=(n, JOINTS)).astype(np.float32),
        "embodiment/ee": rng.normal(size=(n, EE)).astype(np.float32),
    }
    for side, s in enumerate(("left", "right")):
        press = np.array([_press(t, n, start_in_contact, side) for t in range(n)], dtype=np.float32)
        depth = np.zeros((n, TAC, TAC), dtype=np.float32)
        depth[:, 4:12, 4:12] = press[:, None, None]
        rgb = np.full((n, TAC, TAC, 3), (90, 120, 160), dtype=np.uint8)
        rgb[press > 0, 4:12, 4:12] = 230
        g = f"tactile/{s}_tactile"
        arrays[f"{g}/rgb"] = rgb
        arrays[f"{g}/depth"] = depth
        arrays[f"{g}/press_depth"] = press
        arrays[f"{g}/marker"] = rng.normal(size=(n, MARKERS, 2)).astype(np.float32)
        arrays[f"{g}/pose"] = rng.normal(size=(n, 7)).astype(np.float32)
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value)
    return arrays


@pytest.fixture(scope="module")
def univtac_files(tmp_path_factory) -> tuple[Path, list[dict[str, np.ndarray]]]:
    folder = tmp_path_factory.mktemp("univtac") / "insert_tube"
    folder.mkdir()
    # Named so that a plain string sort would put episode10 before episode2.
    names = ["episode2.hdf5", "episode10.hdf5", "episode11.hdf5"]
    arrays = [
        write_univtac_episode(folder / name, n, contact, seed=i)
        for i, (name, (n, contact)) in enumerate(zip(names, EPISODES, strict=True))
    ]
    return folder, arrays


@pytest.fixture(scope="module")
def imported(univtac_files, tmp_path_factory) -> tuple[Path, str]:
    folder, _ = univtac_files
    root = tmp_path_factory.mktemp("out") / "univtac_ds"
    proc = run_cli(
        "lerobot-caat-import-univtac",
        f"--input={folder}",
        "--dataset.repo_id=local/univtac_test",
        f"--dataset.root={root}",
        "--include_depth=true",
        "--include_marker=true",
        "--paths.state=[embodiment/joint,embodiment/ee]",
        "--fps=10",
    )
    return root, proc.stdout


def test_import_keys_shapes_labels_actions(univtac_files, imported):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _, arrays = univtac_files
    root, _ = imported
    ds = LeRobotDataset("local/univtac_test", root=root)
    assert ds.meta.total_episodes == len(EPISODES)
    assert ds.meta.total_frames == sum(n for n, _ in EPISODES)
    assert ds.fps == 10
    shapes = {k: tuple(ft["shape"]) for k, ft in ds.meta.features.items()}
    assert shapes["observation.images.head"] == (CAM, CAM, 3)
    assert shapes["observation.images.wrist"] == (CAM, CAM, 3)
    assert shapes["observation.images.tactile_left"] == (TAC, TAC, 3)
    assert shapes["observation.tactile.right_depth"] == (TAC, TAC)
    assert shapes["observation.tactile.left_marker"] == (MARKERS, 2)
    assert shapes["observation.state"] == (JOINTS + EE,)
    assert shapes["action"] == (JOINTS,)
    assert shapes["observation.contact"] == (2,)
    for e, ep in enumerate(arrays):
        start = int(ds.meta.episodes["dataset_from_index"][e])
        n = len(ep["embodiment/joint"])
        items = [ds[start + t] for t in range(n)]
        assert all(int(it["episode_index"]) == e for it in items)
        press = np.stack([ep[f"tactile/{s}_tactile/press_depth"] for s in ("left", "right")], axis=1)
        contact = np.stack([it["observation.contact"].numpy() for it in items])
        np.testing.assert_array_equal(contact, (press > THRESHOLD).astype(np.float32))
        state = np.stack([it["observation.state"].numpy() for it in items])
        np.testing.assert_array_equal(state, np.concatenate([ep["embodiment/joint"], ep["embodiment/ee"]], 1))
        # action_t = joint_{t+1}; the last frame repeats its own joints.
        action = np.stack([it["action"].numpy() for it in items])
        joint = ep["embodiment/joint"]
        np.testing.assert_array_equal(action, np.concatenate([joint[1:], joint[-1:]]))
        img = items[0]["observation.images.tactile_right"]
        assert img.dtype.is_floating_point and tuple(img.shape) == (3, TAC, TAC)
        np.testing.assert_array_equal(
            (img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8), ep["tactile/right_tactile/rgb"][0]
        )
        depth = items[-1]["observation.tactile.left_depth"].numpy()
        np.testing.assert_array_equal(depth, ep["tactile/left_tactile/depth"][-1])
        np.testing.assert_array_equal(
            items[1]["observation.tactile.right_marker"].numpy(), ep["tactile/right_tactile/marker"][1]
        )
    assert ds[0]["task"] == "insert tube"  # the folder's name: no flag, no file attribute


def test_import_reports_start_in_contact_and_writes_reference(imported):
    import cv2

    root, stdout = imported
    assert "this task starts in contact" in stdout and "--policy.reference_mode=image" in stdout
    assert "1 of 3 episodes start in contact" in stdout
    record = json.loads((root / "meta" / "caat_import.json").read_text())
    assert record["summary"]["contact_at_start"] == [[], ["left", "right"], []]
    assert [Path(f).name for f in record["summary"]["files"]] == [
        "episode2.hdf5",
        "episode10.hdf5",
        "episode11.hdf5",
    ]
    assert record["settings"]["contact_depth_threshold"] == THRESHOLD
    for s in ("left", "right"):
        ref = cv2.cvtColor(
            cv2.imread(str(root / "meta" / "tactile_reference" / f"tactile_{s}.png")), cv2.COLOR_BGR2RGB
        )
        np.testing.assert_array_equal(ref, np.broadcast_to(np.array([90, 120, 160], np.uint8), (TAC, TAC, 3)))


def test_train_two_steps_on_imported_dataset(imported, tmp_path):
    root, _ = imported
    refs = ",".join(str(root / "meta" / "tactile_reference" / f"tactile_{s}.png") for s in ("left", "right"))
    ckpt, _ = lerobot_train(
        "caat_act",
        ("local/univtac_test", root),
        tmp_path / "train",
        *TINY_ACT_ARGS,
        "--policy.reference_mode=image",
        f"--policy.reference_images=[{refs}]",
    )
    assert (ckpt / "model.safetensors").is_file()


def test_missing_path_and_wrong_shape_are_named(tmp_path):
    from lerobot_caat.datasets.univtac import UniVTACImportOptions, import_univtac

    folder = tmp_path / "bad"
    folder.mkdir()
    write_univtac_episode(folder / "episode0.hdf5", 4, False, seed=0)
    with h5py.File(folder / "episode0.hdf5", "a") as f:
        del f["tactile/right_tactile/press_depth"]
        del f["tactile/left_tactile/marker"]
        f.create_dataset("tactile/left_tactile/marker", data=np.zeros((4, 9), np.float32))
    opts = UniVTACImportOptions(input=f"{folder}/*.hdf5")
    with pytest.raises(
        KeyError, match=r"episode0.hdf5: HDF5 path 'tactile/right_tactile/press_depth' not found"
    ):
        import_univtac(opts, "local/bad", tmp_path / "ds")
    opts = UniVTACImportOptions(input=str(folder), include_marker=True)
    opts.paths.tactile_press_depth = "tactile/left_tactile/press_depth"  # remapped: both pads read the left
    with pytest.raises(
        ValueError, match=r"'tactile/left_tactile/marker' has shape \(4, 9\), expected \(T, N, 2\)"
    ):
        import_univtac(opts, "local/bad", tmp_path / "ds2")
