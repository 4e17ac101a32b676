"""Convert UniVTAC episode HDF5 files (one file per episode) to a LeRobotDataset v3.

Two layouts are read, detected per file and per sensor (see ``docs/univtac.md``):

- the **released** files (``<task>/clean/<seed>.hdf5``): tactile groups ``tactile/{left,right}_gsmini``,
  ``depth`` = the gel camera's raw distance in mm (lower = closer), no ``press_depth``;
- the **current writer**'s files: groups ``tactile/{left,right}_tactile``, plus ``press_depth`` (mm of gel
  indentation, 0 = no press).

Both share the rest (UniVTAC's ``HDF5Handler.dict_to_hdf5``)::

    observation/{camera}/rgb       (T,) S<n>            one JPEG per frame (cameras head, wrist)
    tactile/<group>/rgb            (T,) S<n>            one JPEG per frame (plain gel image)
    tactile/<group>/rgb_marker     (T,) S<n>            one JPEG per frame (gel image with markers)
    tactile/<group>/depth          (T, H, W) float32    camera distance, mm
    tactile/<group>/press_depth    (T, H, W) float32    indentation, mm (current writer only)
    tactile/<group>/marker         (T, 2, N, 2) float32 [initial, current] marker positions
    embodiment/joint               (T, 9) float32       7 arm joints + 2 finger joints
    embodiment/ee                  (T, 7) float32

No HDF5 attributes are written, so the frame rate and the task come from ``--fps`` / ``--task`` (or from
root attributes of files written by other tools). What is written: cameras as ``observation.images.<camera>``,
the tactile image as ``observation.images.tactile_<sensor>``, optionally
``observation.tactile.<sensor>_depth`` (H, W) and ``observation.tactile.<sensor>_marker`` (N, D)
displacements (current - initial), ``observation.state``, ``action`` and ``observation.contact`` (S,).
"""

import glob
import json
import logging
import re
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

# Written into the dataset: the settings and what the import found.
IMPORT_RECORD = "meta/caat_import.json"
REFERENCE_DIR = "meta/tactile_reference"
NEXT_JOINT = "next_joint"
TACTILE_IMAGES = ("rgb_marker", "rgb")
# Where a sensor's contact label came from: the current writer's indentation map, or the released depth.
FROM_PRESS_DEPTH, FROM_DEPTH = "press_depth", "depth"
# Root attributes tried, in order, for the task string and the frame rate when no flag gives them. UniVTAC's
# writer stores none; other tools may.
TASK_ATTRIBUTES = ("task", "instruction", "language_instruction", "task_name")
FPS_ATTRIBUTES = ("fps", "control_freq", "frequency")


@dataclass
class UniVTACPaths:
    """HDF5 paths inside one episode file; ``{camera}`` / ``{sensor}`` are filled from the name lists."""

    # Camera names: each becomes `observation.images.<camera>`.
    cameras: list[str] = field(default_factory=lambda: ["head", "wrist"])
    # Tactile sensor names: each becomes `observation.images.tactile_<sensor>`.
    sensors: list[str] = field(default_factory=lambda: ["left", "right"])
    # (T,) encoded or (T, H, W, 3) uint8 RGB frames of a camera.
    camera_rgb: str = "observation/{camera}/rgb"
    # The group of a sensor's arrays, tried in order: the released files' name, then the current writer's.
    tactile_groups: list[str] = field(
        default_factory=lambda: ["tactile/{sensor}_gsmini", "tactile/{sensor}_tactile"]
    )
    # (T, D) arrays concatenated, in order, into `observation.state`.
    state: list[str] = field(default_factory=lambda: ["embodiment/joint"])
    # (T, J) joint positions: `action_source=next_joint` makes the action from them.
    joint: str = "embodiment/joint"


@dataclass
class UniVTACImportOptions:
    """How the episodes are converted (everything but the output dataset)."""

    # A folder of episode files (*.hdf5, *.h5), or a glob pattern. Episodes are naturally sorted by path.
    input: str = ""
    # HDF5 paths inside each file.
    paths: UniVTACPaths = field(default_factory=UniVTACPaths)
    # Which gel image becomes `observation.images.tactile_<sensor>`: "rgb_marker" (with markers, what
    # UniVTAC's own ACT / pi0 readers train on) or "rgb" (plain).
    tactile_image: str = "rgb_marker"
    # "next_joint": action_t = joint_{t+1} (the last frame repeats its own joints), i.e. absolute joint
    # targets, as UniVTAC's readers pair them; or an HDF5 path of a (T, A) array recorded in the files.
    action_source: str = NEXT_JOINT
    # Keep only the first N columns of `paths.joint`, in the state and in next_joint actions. 8 = UniVTAC's
    # readers and its `take_action(qpos)`: 7 arm joints + the first finger (the second mirrors it). None: all.
    joint_dims: int | None = None
    # Current-writer files: a sensor is in contact when its largest `press_depth` (mm) exceeds this.
    contact_depth_threshold: float = 1e-4
    # Released files (no `press_depth`): a sensor is in contact when its smallest `depth` (mm) is below this.
    # 28.0 = UniVTAC's GelSight Mini contact bound (gel surface at 28.3 mm); see docs/univtac.md.
    depth_contact_below: float = 28.0
    # Also write `observation.tactile.<sensor>_depth` (H, W) float32 depth maps (mm).
    include_depth: bool = False
    # Also write `observation.tactile.<sensor>_marker` (N, D) float32 displacements (current - initial).
    include_marker: bool = False
    # Task string of every episode. None: the file's root attribute (task, instruction, ...); an error
    # when a file has none (UniVTAC's files have none).
    task: str | None = None
    # Frames per second. None: the file's `fps`/`control_freq`/`frequency` attribute; an error when a file
    # has none (UniVTAC's files have none; they are saved at 60 Hz).
    fps: int | None = None


def natural_key(path: Path) -> list:
    """Sort key putting episode2 before episode10."""
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", str(path))]


def find_episode_files(pattern: str) -> list[Path]:
    """The episode files named by a folder or a glob pattern, naturally sorted."""
    if not pattern:
        raise ValueError("`--input` is empty: name a folder of UniVTAC episode HDF5 files or a glob pattern.")
    p = Path(pattern)
    if p.is_dir():
        files = [f for f in p.iterdir() if f.suffix in (".hdf5", ".h5") and f.is_file()]
    elif p.is_file():
        files = [p]
    else:
        files = [Path(f) for f in glob.glob(pattern, recursive=True) if Path(f).is_file()]
    if not files:
        raise FileNotFoundError(f"`--input={pattern}`: no episode files (*.hdf5, *.h5) found there.")
    return sorted(files, key=natural_key)


def _read(h5, file: Path, path: str, what: str, fix: str = "remap it with the matching `--paths.*` flag"):
    if path not in h5:
        raise KeyError(
            f"{file}: HDF5 path {path!r} not found (expected {what}): {fix} "
            "(see `lerobot-caat-import-univtac --help`)."
        )
    return h5[path][()]


def _decode_images(arr: np.ndarray, file: Path, path: str) -> np.ndarray:
    """(T, H, W, 3) uint8 frames from raw uint8/float arrays or per-frame encoded PNG/JPEG bytes.

    Encoded frames are decoded with OpenCV and kept in the order they were encoded from: UniVTAC encodes
    its RGB frames with ``cv2.imencode`` and trains on ``cv2.imdecode``'s output, so that output is RGB."""
    if arr.dtype.kind in ("S", "O", "V") or (arr.ndim == 2 and arr.dtype == np.uint8):
        import cv2

        frames = []
        for i, raw in enumerate(arr):
            buf = np.frombuffer(bytes(raw), dtype=np.uint8) if not isinstance(raw, np.ndarray) else raw
            img = cv2.imdecode(buf.astype(np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise ValueError(f"{file}: {path!r} frame {i} is not a decodable PNG/JPEG image.")
            frames.append(img)
        arr = np.stack(frames)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise ValueError(
            f"{file}: {path!r} has shape {arr.shape}, expected (T, H, W, 3) RGB frames "
            "(or (T,) encoded images)."
        )
    if arr.dtype != np.uint8:
        # Float frames in [0, 1] (or [0, 255] when larger values occur).
        scale = 255.0 if arr.max() <= 1.0 else 1.0
        arr = np.clip(np.rint(arr.astype(np.float64) * scale), 0, 255).astype(np.uint8)
    return arr


def _frames_check(arr: Any, n: int | None, file: Path, path: str) -> int:
    if n is not None and arr.shape[0] != n:
        raise ValueError(
            f"{file}: {path!r} has {arr.shape[0]} frames, expected {n} (the length of the episode's "
            "other arrays)."
        )
    return arr.shape[0]


def _tactile_group(h5, file: Path, sensor: str, paths: UniVTACPaths) -> str:
    tried = [g.format(sensor=sensor) for g in paths.tactile_groups]
    for group in tried:
        if group in h5:
            return group
    present = sorted(h5["tactile"].keys()) if "tactile" in h5 else []
    raise KeyError(
        f"{file}: no tactile group for sensor {sensor!r}: tried {tried} (released files: '<sensor>_gsmini', "
        f"UniVTAC's current writer: '<sensor>_tactile'); the file has {present} under 'tactile/'. Remap with "
        "`--paths.tactile_groups` or `--paths.sensors`."
    )


def _finite_depth(depth: np.ndarray) -> np.ndarray:
    """Depth maps with non-finite pixels (nothing seen) set to the largest finite value (the far plane)."""
    depth = depth.astype(np.float32)
    bad = ~np.isfinite(depth)
    if bad.any():
        depth[bad] = depth[~bad].max() if (~bad).any() else 0.0
    return depth


def _per_frame(dataset, reduce: str) -> np.ndarray:
    """Per-frame min ("min") or max ("max") of a (T, ...) HDF5 dataset, read a block of frames at a time (a
    released depth map is 300 KB a frame). Non-finite pixels (nothing seen) count as far / unpressed."""
    out = np.empty(dataset.shape[0], np.float64)
    for start in range(0, dataset.shape[0], 64):
        block = dataset[start : start + 64].astype(np.float64).reshape(-1, int(np.prod(dataset.shape[1:])))
        if reduce == "min":
            out[start : start + len(block)] = np.where(np.isfinite(block), block, np.inf).min(axis=1)
        else:
            out[start : start + len(block)] = np.where(np.isfinite(block), block, 0.0).max(axis=1)
    return out


def _read_sensor(
    h5, file: Path, s: str, opts: UniVTACImportOptions, ep: dict[str, Any], n: int | None
) -> int:
    """One tactile sensor's image, contact label (and its source) and optional depth / marker fields."""
    group = _tactile_group(h5, file, s, opts.paths)
    ep["groups"][s] = group
    path = f"{group}/{opts.tactile_image}"
    ep[f"rgb/{s}"] = _decode_images(
        _read(
            h5,
            file,
            path,
            "(T,) encoded tactile images",
            fix=f"choose another with `--tactile_image` (one of {list(TACTILE_IMAGES)})",
        ),
        file,
        path,
    )
    n = _frames_check(ep[f"rgb/{s}"], n, file, path)
    has_depth = f"{group}/depth" in h5
    if has_depth:
        shape = h5[f"{group}/depth"].shape
        if len(shape) != 3 and not (len(shape) == 4 and shape[-1] == 1):
            raise ValueError(f"{file}: '{group}/depth' has shape {shape}, expected (T, H, W).")
        n = _frames_check(h5[f"{group}/depth"], n, file, f"{group}/depth")
    if f"{group}/press_depth" in h5:
        # Current writer: indentation in mm, 0 where the gel is not pressed.
        n = _frames_check(h5[f"{group}/press_depth"], n, file, f"{group}/press_depth")
        press = _per_frame(h5[f"{group}/press_depth"], "max")
        ep["source"][s] = FROM_PRESS_DEPTH
        ep[f"signal/{s}"] = press
        ep[f"contact/{s}"] = press > opts.contact_depth_threshold
        # How far from contact a frame is (>= 0: not in contact): picks the no-contact reference frame.
        ep[f"slack/{s}"] = opts.contact_depth_threshold - press
    elif has_depth:
        # Released files: the gel camera's distance to what it sees; below the contact level = pressed in.
        near = _per_frame(h5[f"{group}/depth"], "min")
        ep["source"][s] = FROM_DEPTH
        ep[f"signal/{s}"] = near
        ep[f"contact/{s}"] = near < opts.depth_contact_below
        ep[f"slack/{s}"] = near - opts.depth_contact_below
    else:
        raise KeyError(
            f"{file}: neither '{group}/press_depth' (UniVTAC's current writer) nor '{group}/depth' (its "
            f"released files) found: no contact label for sensor {s!r}."
        )
    if opts.include_depth:
        if not has_depth:
            raise KeyError(
                f"{file}: '{group}/depth' not found (expected (T, H, W) depth maps for --include_depth)."
            )
        depth = _finite_depth(h5[f"{group}/depth"][()])
        ep[f"depth/{s}"] = depth.reshape(depth.shape[:3])
    if opts.include_marker:
        path = f"{group}/marker"
        marker = _read(
            h5,
            file,
            path,
            "(T, 2, N, 2) [initial, current] marker positions",
            fix="leave markers out with `--include_marker=false`",
        )
        if marker.ndim != 4 or marker.shape[1] != 2 or marker.shape[-1] not in (2, 3):
            raise ValueError(
                f"{file}: {path!r} has shape {marker.shape}, expected (T, 2, N, 2): [initial, current] "
                "marker positions per frame, as UniVTAC's writer stores them."
            )
        n = _frames_check(marker, n, file, path)
        marker = marker.astype(np.float32)
        ep[f"marker/{s}"] = marker[:, 1] - marker[:, 0]
    return n


def _joint_columns(arr: np.ndarray, file: Path, path: str, opts: UniVTACImportOptions) -> np.ndarray:
    if opts.joint_dims is None or path != opts.paths.joint:
        return arr
    if opts.joint_dims > arr.shape[1]:
        raise ValueError(
            f"{file}: `--joint_dims={opts.joint_dims}` but {path!r} has only {arr.shape[1]} columns."
        )
    return arr[:, : opts.joint_dims]


def read_episode(file: Path, opts: UniVTACImportOptions) -> dict[str, Any]:
    """Every array the import needs from one episode file, checked; ``T`` frames each."""
    import h5py

    p = opts.paths
    ep: dict[str, Any] = {"file": file, "groups": {}, "source": {}}
    n: int | None = None
    with h5py.File(file, "r") as h5:
        for cam in p.cameras:
            path = p.camera_rgb.format(camera=cam)
            ep[f"cam/{cam}"] = _decode_images(_read(h5, file, path, "(T, H, W, 3) RGB"), file, path)
            n = _frames_check(ep[f"cam/{cam}"], n, file, path)
        for s in p.sensors:
            n = _read_sensor(h5, file, s, opts, ep, n)
        parts = []
        for path in p.state:
            arr = _read(h5, file, path, "(T, D) state array").astype(np.float32)
            arr = arr.reshape(arr.shape[0], -1) if arr.ndim > 1 else arr[:, None]
            n = _frames_check(arr, n, file, path)
            parts.append(_joint_columns(arr, file, path, opts))
        if not parts:
            raise ValueError("`--paths.state` is empty: name at least one HDF5 array for observation.state.")
        ep["state"] = np.concatenate(parts, axis=1)
        ep["state_widths"] = [a.shape[1] for a in parts]
        if opts.action_source == NEXT_JOINT:
            joint = _read(h5, file, p.joint, "(T, J) joint positions").astype(np.float32)
            joint = _joint_columns(joint.reshape(joint.shape[0], -1), file, p.joint, opts)
            n = _frames_check(joint, n, file, p.joint)
            # action_t = joint_{t+1}: the joint target the next frame reached; the last frame holds still.
            ep["action"] = np.concatenate([joint[1:], joint[-1:]], axis=0)
        else:
            act = _read(h5, file, opts.action_source, "(T, A) actions").astype(np.float32)
            act = act.reshape(act.shape[0], -1) if act.ndim > 1 else act[:, None]
            n = _frames_check(act, n, file, opts.action_source)
            ep["action"] = act
    if not n:
        raise ValueError(f"{file}: the episode has no frames.")
    ep["length"] = n
    ep["contact"] = np.stack([ep[f"contact/{s}"] for s in p.sensors], axis=1).astype(np.float32)
    return ep


def read_attributes(file: Path) -> dict[str, Any]:
    """The file's root attributes (UniVTAC's writer stores none)."""
    import h5py

    with h5py.File(file, "r") as h5:
        return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in h5.attrs.items()}


def episode_task(file: Path, attrs: dict[str, Any], opts: UniVTACImportOptions) -> str:
    """The task string: the flag, else a root attribute of the file; an error naming `--task` otherwise."""
    if opts.task:
        return opts.task
    for name in TASK_ATTRIBUTES:
        value = attrs.get(name)
        if isinstance(value, str) and value.strip():
            return value.strip()
    raise ValueError(
        f"{file}: no task: the file has no root attribute {list(TASK_ATTRIBUTES)} (UniVTAC's writer stores "
        "none, and its folder names, e.g. `clean`, are not tasks). Pass --task='<the instruction>'."
    )


def episode_fps(file: Path, attrs: dict[str, Any], opts: UniVTACImportOptions) -> int:
    """Frames per second: the flag, else a root attribute; an error naming `--fps` otherwise."""
    if opts.fps is not None:
        return opts.fps
    for name in FPS_ATTRIBUTES:
        if name in attrs:
            return int(round(float(attrs[name])))
    raise ValueError(
        f"{file}: no frame rate: the file has no root attribute {list(FPS_ATTRIBUTES)} (UniVTAC's writer "
        "stores none; its demonstrations are saved at 60 Hz). Pass --fps=60 (or the rate the files were "
        "saved at)."
    )


def _state_names(paths: UniVTACPaths, widths: list[int]) -> list[str]:
    return [
        f"{path.rsplit('/', 1)[-1]}_{i}"
        for path, w in zip(paths.state, widths, strict=True)
        for i in range(w)
    ]


def dataset_features(ep: dict[str, Any], opts: UniVTACImportOptions, video: bool) -> dict[str, dict]:
    """LeRobotDataset feature spec, from the first episode's shapes."""
    vis = "video" if video else "image"
    hwc = ["height", "width", "channels"]
    p = opts.paths
    feats: dict[str, dict] = {}
    for cam in p.cameras:
        feats[f"observation.images.{cam}"] = {"dtype": vis, "shape": ep[f"cam/{cam}"].shape[1:], "names": hwc}
    for s in p.sensors:
        feats[f"observation.images.tactile_{s}"] = {
            "dtype": vis,
            "shape": ep[f"rgb/{s}"].shape[1:],
            "names": hwc,
        }
    for s in p.sensors:
        if opts.include_depth:
            feats[f"observation.tactile.{s}_depth"] = {
                "dtype": "float32",
                "shape": ep[f"depth/{s}"].shape[1:],
                "names": ["height", "width"],
            }
        if opts.include_marker:
            shape = ep[f"marker/{s}"].shape[1:]
            feats[f"observation.tactile.{s}_marker"] = {
                "dtype": "float32",
                "shape": shape,
                "names": ["marker", "xyz"[: shape[1]]],
            }
    feats["observation.state"] = {
        "dtype": "float32",
        "shape": (ep["state"].shape[1],),
        "names": _state_names(p, ep["state_widths"]),
    }
    a = ep["action"].shape[1]
    joint_name = p.joint.rsplit("/", 1)[-1]
    feats["action"] = {
        "dtype": "float32",
        "shape": (a,),
        "names": [f"{joint_name}_{i}" for i in range(a)] if opts.action_source == NEXT_JOINT else None,
    }
    feats["observation.contact"] = {"dtype": "float32", "shape": (len(p.sensors),), "names": list(p.sensors)}
    return feats


def _check_same_shapes(ep: dict[str, Any], features: dict[str, dict], opts: UniVTACImportOptions) -> None:
    """Every episode must match the first one's feature shapes (a LeRobotDataset has one shape per key)."""
    got = dataset_features(ep, opts, video=False)
    for key, ft in features.items():
        if tuple(got[key]["shape"]) != tuple(ft["shape"]):
            raise ValueError(
                f"{ep['file']}: {key} has shape {tuple(got[key]['shape'])}, but the first episode's is "
                f"{tuple(ft['shape'])}: every episode of a dataset needs the same shapes."
            )


def episode_frames(ep: dict[str, Any], opts: UniVTACImportOptions, task: str):
    """The ``add_frame`` dicts of one episode."""
    p = opts.paths
    for t in range(ep["length"]):
        frame: dict[str, Any] = {f"observation.images.{c}": ep[f"cam/{c}"][t] for c in p.cameras}
        for s in p.sensors:
            frame[f"observation.images.tactile_{s}"] = ep[f"rgb/{s}"][t]
            if opts.include_depth:
                frame[f"observation.tactile.{s}_depth"] = ep[f"depth/{s}"][t]
            if opts.include_marker:
                frame[f"observation.tactile.{s}_marker"] = ep[f"marker/{s}"][t]
        frame["observation.state"] = ep["state"][t]
        frame["action"] = ep["action"][t]
        frame["observation.contact"] = ep["contact"][t]
        frame["task"] = task
        yield frame


@dataclass
class ImportSummary:
    """What the import found, also written to ``meta/caat_import.json``."""

    # Episode files in dataset order.
    files: list[str] = field(default_factory=list)
    # Frames per episode.
    lengths: list[int] = field(default_factory=list)
    # Task string per episode.
    tasks: list[str] = field(default_factory=list)
    # Per episode, sensor -> the HDF5 group read (`tactile/left_gsmini` in released files, ...).
    tactile_groups: list[dict[str, str]] = field(default_factory=list)
    # Per episode, sensor -> where its contact labels came from: "press_depth" (current writer) or "depth".
    contact_sources: list[dict[str, str]] = field(default_factory=list)
    # Per episode, the sensors in contact at frame 0.
    contact_at_start: list[list[str]] = field(default_factory=list)
    # Per episode, per sensor: the fraction of frames in contact.
    contact_rates: list[dict[str, float]] = field(default_factory=list)
    # Per sensor: the frame farthest from contact over all episodes (the reference candidate): episode, frame,
    # source and value (max press depth or min depth, mm), in_contact.
    least_pressed: dict[str, dict] = field(default_factory=dict)
    # Per sensor: the written no-contact reference image (None when every frame is in contact).
    reference_images: dict[str, str | None] = field(default_factory=dict)
    # Per sensor, with include_marker / include_depth: the written `.npy` references of those float fields.
    reference_arrays: dict[str, str] = field(default_factory=dict)
    fps: int = 0

    def tasks_starting_in_contact(self) -> dict[str, int]:
        """Task -> number of its episodes that start in contact (on any sensor)."""
        out: dict[str, int] = {}
        for task, sensors in zip(self.tasks, self.contact_at_start, strict=True):
            if sensors:
                out[task] = out.get(task, 0) + 1
        return out


def _check_options(opts: UniVTACImportOptions) -> None:
    if opts.tactile_image not in TACTILE_IMAGES:
        raise ValueError(f"`--tactile_image={opts.tactile_image}` must be one of {list(TACTILE_IMAGES)}.")
    if opts.contact_depth_threshold < 0:
        raise ValueError(f"`--contact_depth_threshold={opts.contact_depth_threshold}` must be >= 0 (mm).")
    if opts.joint_dims is not None and opts.joint_dims < 1:
        raise ValueError(f"`--joint_dims={opts.joint_dims}` must be >= 1 (or unset for every joint column).")
    if opts.fps is not None and opts.fps <= 0:
        raise ValueError(f"`--fps={opts.fps}` must be > 0.")


def import_univtac(
    opts: UniVTACImportOptions,
    repo_id: str,
    root: Path,
    video: bool = False,
    image_writer_threads: int = 4,
    overwrite: bool = False,
) -> ImportSummary:
    """Convert the episode files to a LeRobotDataset v3 at ``root``; returns what it found."""
    _check_options(opts)
    files = find_episode_files(opts.input)
    # Task and rate of every file first: a missing one fails before anything is written.
    tasks, rates = [], []
    for file in files:
        attrs = read_attributes(file)
        tasks.append(episode_task(file, attrs, opts))
        rates.append(episode_fps(file, attrs, opts))
    other = next((i for i, r in enumerate(rates) if r != rates[0]), None)
    if other is not None:
        raise ValueError(
            f"{files[0]} records {rates[0]} fps but {files[other]} records {rates[other]}: one dataset has "
            "one fps; import them separately, or pass --fps."
        )
    if root.exists():
        if not overwrite:
            raise FileExistsError(
                f"{root} already exists: choose another --dataset.root, or pass --overwrite=true to "
                "replace it."
            )
        shutil.rmtree(root)
    try:
        return _import(opts, files, tasks, rates[0], repo_id, root, video, image_writer_threads)
    except BaseException:
        # A half-written dataset would make the re-run refuse the root: remove what this run created.
        shutil.rmtree(root, ignore_errors=True)
        raise


def _import(
    opts: UniVTACImportOptions,
    files: list[Path],
    tasks: list[str],
    fps: int,
    repo_id: str,
    root: Path,
    video: bool,
    image_writer_threads: int,
) -> ImportSummary:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    summary = ImportSummary(fps=fps)
    sensors = opts.paths.sensors
    ds = None
    features: dict[str, dict] = {}
    # Per sensor, its frame farthest from contact: (slack, rgb, depth frame | None, marker shape | None).
    best: dict[str, tuple] = {}
    for e, (file, task) in enumerate(
        zip(tqdm(files, desc="importing UniVTAC episodes", unit="ep"), tasks, strict=True)
    ):
        ep = read_episode(file, opts)
        if ds is None:
            features = dataset_features(ep, opts, video)
            ds = LeRobotDataset.create(
                repo_id=repo_id,
                fps=fps,
                features=features,
                root=root,
                robot_type="univtac",
                use_videos=video,
                image_writer_threads=image_writer_threads,
            )
        else:
            _check_same_shapes(ep, features, opts)
        for frame in episode_frames(ep, opts, task):
            ds.add_frame(frame)
        ds.save_episode()
        summary.files.append(str(file))
        summary.lengths.append(int(ep["length"]))
        summary.tasks.append(task)
        summary.tactile_groups.append(dict(ep["groups"]))
        summary.contact_sources.append(dict(ep["source"]))
        summary.contact_at_start.append([s for i, s in enumerate(sensors) if ep["contact"][0, i] > 0.5])
        summary.contact_rates.append({s: float(np.mean(ep[f"contact/{s}"])) for s in sensors})
        for s in sensors:
            slack = ep[f"slack/{s}"]
            t = int(np.argmax(slack))
            if s not in best or slack[t] > best[s][0]:
                depth = ep[f"depth/{s}"][t].copy() if opts.include_depth else None
                marker = ep[f"marker/{s}"].shape[1:] if opts.include_marker else None
                best[s] = (float(slack[t]), ep[f"rgb/{s}"][t].copy(), depth, marker)
                summary.least_pressed[s] = {
                    "episode": e,
                    "frame": t,
                    "source": ep["source"][s],
                    "value": float(ep[f"signal/{s}"][t]),
                    "in_contact": bool(ep[f"contact/{s}"][t]),
                }
    ds.finalize()
    _write_references(root, opts, best, summary)
    record = {"settings": asdict(opts), "summary": asdict(summary), "video": video, "repo_id": repo_id}
    (root / IMPORT_RECORD).write_text(json.dumps(record, indent=2, sort_keys=True))
    return summary


def _write_references(root: Path, opts: UniVTACImportOptions, best: dict[str, tuple], summary: ImportSummary):
    """No-contact references per sensor, for `--policy.reference_mode=image`."""
    import cv2

    ref_dir = root / REFERENCE_DIR
    ref_dir.mkdir(parents=True, exist_ok=True)
    for s, (slack, image, depth, marker_shape) in best.items():
        untouched = slack >= 0
        summary.reference_images[s] = None
        if untouched:
            path = ref_dir / f"tactile_{s}.png"
            cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            summary.reference_images[s] = str(path)
            if depth is not None:
                np.save(ref_dir / f"{s}_depth.npy", depth)
                summary.reference_arrays[f"{s}_depth"] = str(ref_dir / f"{s}_depth.npy")
        if marker_shape is not None:
            # Displacements are measured from the untouched marker grid: zero is the exact no-contact marker
            # reference, whether or not any frame is untouched.
            np.save(ref_dir / f"{s}_marker.npy", np.zeros(marker_shape, np.float32))
            summary.reference_arrays[f"{s}_marker"] = str(ref_dir / f"{s}_marker.npy")


def start_in_contact_report(summary: ImportSummary, sensors: list[str]) -> str:
    """Per task: how many episodes start in contact and which reference mode to train them with."""
    lines = []
    starting = summary.tasks_starting_in_contact()
    refs = [summary.reference_images.get(s) for s in sensors]
    ref_flag = (
        f"--policy.reference_images='[{','.join(refs)}]'"
        if all(refs)
        else "--policy.reference_images='[...]' (no-contact images: import a lift_bottle or lift_can "
        "episode, which start untouched, with the same sensors)"
    )
    for task in dict.fromkeys(summary.tasks):
        n = summary.tasks.count(task)
        if task in starting:
            lines.append(
                f"task {task!r}: {starting[task]} of {n} episodes start in contact: train with "
                f"`--policy.reference_mode=image` and a no-contact reference ({ref_flag}); the default "
                "first_frame reference would be a pressed gel."
            )
        else:
            lines.append(
                f"task {task!r}: 0 of {n} episodes start in contact; the first_frame reference works."
            )
    for s in sensors:
        lp = summary.least_pressed[s]
        what = f"{'max press depth' if lp['source'] == FROM_PRESS_DEPTH else 'min depth'} {lp['value']:g} mm"
        if summary.reference_images.get(s):
            lines.append(
                f"no-contact reference for tactile_{s}: {summary.reference_images[s]} (episode "
                f"{lp['episode']}, frame {lp['frame']}, {what})."
            )
        else:
            lines.append(
                f"no untouched frame for tactile_{s} (least pressed: episode {lp['episode']} frame "
                f"{lp['frame']}, {what}): no reference image written."
            )
    for name, path in summary.reference_arrays.items():
        lines.append(f"no-contact reference for observation.tactile.{name}: {path}.")
    return "\n".join(lines)
