"""Convert UniVTAC episode HDF5 files (one file per episode) to a LeRobotDataset v3.

The layout read by default (every path is a template, remappable with ``--paths.*``)::

    observation/{camera}/rgb               (T, H, W, 3) uint8   camera = head, wrist
    tactile/{sensor}_tactile/rgb           (T, H, W, 3) uint8   sensor = left, right
    tactile/{sensor}_tactile/depth         (T, H, W)    float   taxel-style depth map
    tactile/{sensor}_tactile/press_depth   (T,) | (T, 1) | (T, H, W) float: how far the gel is pressed in
    tactile/{sensor}_tactile/marker        (T, N, 2|3)  float   marker displacements
    embodiment/joint                       (T, J)       float   joint positions
    embodiment/ee                          (T, E)       float   end-effector pose

Images may also be stored encoded, one PNG/JPEG byte string per frame (``(T,)`` of bytes); they are
decoded with OpenCV and kept in the channel order they were encoded from.

What is written (see ``docs/univtac.md``): cameras as ``observation.images.<camera>``, tactile RGB as
``observation.images.tactile_<sensor>``, optionally ``observation.tactile.<sensor>_depth`` (H, W) and
``observation.tactile.<sensor>_marker`` (N, D) float32, ``observation.state`` (the ``paths.state``
arrays concatenated), ``action`` (``action_source``), ``observation.contact`` (S,) float32 =
``max(press_depth) > contact_depth_threshold`` per sensor.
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
NEXT_JOINT = "next_joint"
DEFAULT_FPS = 20
# Root-group attributes tried, in order, for the task string and the frame rate when no flag gives them.
TASK_ATTRIBUTES = ("task", "instruction", "language_instruction", "task_name")
FPS_ATTRIBUTES = ("fps", "control_freq", "frequency")


@dataclass
class UniVTACPaths:
    """HDF5 paths inside one episode file; ``{camera}`` / ``{sensor}`` are filled from the name lists."""

    # Camera names: each becomes `observation.images.<camera>`.
    cameras: list[str] = field(default_factory=lambda: ["head", "wrist"])
    # Tactile sensor names: each becomes `observation.images.tactile_<sensor>`.
    sensors: list[str] = field(default_factory=lambda: ["left", "right"])
    # (T, H, W, 3) uint8 RGB frames of a camera.
    camera_rgb: str = "observation/{camera}/rgb"
    # (T, H, W, 3) uint8 tactile RGB frames of a sensor.
    tactile_rgb: str = "tactile/{sensor}_tactile/rgb"
    # (T, H, W) float depth map of a sensor (read with `include_depth`).
    tactile_depth: str = "tactile/{sensor}_tactile/depth"
    # (T,), (T, 1) or (T, H, W) press depth of a sensor: the contact label's source.
    tactile_press_depth: str = "tactile/{sensor}_tactile/press_depth"
    # (T, N, 2) or (T, N, 3) float marker displacements of a sensor (read with `include_marker`).
    tactile_marker: str = "tactile/{sensor}_tactile/marker"
    # (T, D) float arrays concatenated, in order, into `observation.state`.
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
    # "next_joint": action_t = joint_{t+1} (the last frame repeats its own joints), i.e. absolute joint
    # targets; or an HDF5 path of a (T, A) array recorded in the files.
    action_source: str = NEXT_JOINT
    # Contact label: max press depth of a sensor (in the file's unit) above this. The default is "pressed at
    # all" (0.1 mm if the files store metres, 0.1 um if millimetres): simulated press depth is exactly 0
    # off contact.
    contact_depth_threshold: float = 1e-4
    # Also write `observation.tactile.<sensor>_depth` (H, W) float32 maps.
    include_depth: bool = False
    # Also write `observation.tactile.<sensor>_marker` (N, D) float32 marker displacements.
    include_marker: bool = False
    # Task string of every episode. None: the file's root attribute (task, instruction, ...), else the
    # name of the folder that holds the file.
    task: str | None = None
    # Frames per second. None: the file's `fps`/`control_freq` attribute, else 20 (see docs/univtac.md).
    fps: int | None = None
    # Largest press depth a frame may have to be saved as a sensor's no-contact reference image.
    # None: `contact_depth_threshold` (any frame labelled "no contact").
    reference_max_press_depth: float | None = None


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


def _read(h5, file: Path, path: str, what: str) -> np.ndarray:
    if path not in h5:
        raise KeyError(
            f"{file}: HDF5 path {path!r} not found (expected {what}). Remap it with the matching "
            "`--paths.*` flag (see `lerobot-caat-import-univtac --help`)."
        )
    return h5[path][()]


def _decode_images(arr: np.ndarray, file: Path, path: str) -> np.ndarray:
    """(T, H, W, 3) uint8 frames from raw uint8/float arrays or per-frame encoded PNG/JPEG bytes."""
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


def _frames_check(arr: np.ndarray, n: int | None, file: Path, path: str) -> int:
    if n is not None and arr.shape[0] != n:
        raise ValueError(
            f"{file}: {path!r} has {arr.shape[0]} frames, expected {n} (the length of the episode's "
            "other arrays)."
        )
    return arr.shape[0]


def read_episode(file: Path, opts: UniVTACImportOptions) -> dict[str, Any]:
    """Every array the import needs from one episode file, checked; ``T`` frames each."""
    import h5py

    p = opts.paths
    ep: dict[str, Any] = {"file": file}
    n: int | None = None
    with h5py.File(file, "r") as h5:
        ep["attrs"] = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in h5.attrs.items()}
        for cam in p.cameras:
            path = p.camera_rgb.format(camera=cam)
            ep[f"cam/{cam}"] = _decode_images(_read(h5, file, path, "(T, H, W, 3) RGB"), file, path)
            n = _frames_check(ep[f"cam/{cam}"], n, file, path)
        for s in p.sensors:
            path = p.tactile_rgb.format(sensor=s)
            ep[f"rgb/{s}"] = _decode_images(_read(h5, file, path, "(T, H, W, 3) RGB"), file, path)
            n = _frames_check(ep[f"rgb/{s}"], n, file, path)
            path = p.tactile_press_depth.format(sensor=s)
            press = _read(h5, file, path, "(T,), (T, 1) or (T, H, W) press depth").astype(np.float64)
            n = _frames_check(press, n, file, path)
            # One number per frame: the deepest press anywhere on the gel.
            ep[f"press/{s}"] = press.reshape(press.shape[0], -1).max(axis=1) if press.ndim > 1 else press
            if opts.include_depth:
                path = p.tactile_depth.format(sensor=s)
                depth = _read(h5, file, path, "(T, H, W) depth map")
                if depth.ndim == 4 and depth.shape[-1] == 1:
                    depth = depth[..., 0]
                if depth.ndim != 3:
                    raise ValueError(f"{file}: {path!r} has shape {depth.shape}, expected (T, H, W).")
                n = _frames_check(depth, n, file, path)
                ep[f"depth/{s}"] = depth.astype(np.float32)
            if opts.include_marker:
                path = p.tactile_marker.format(sensor=s)
                marker = _read(h5, file, path, "(T, N, 2) or (T, N, 3) marker displacements")
                if marker.ndim != 3 or marker.shape[-1] not in (2, 3):
                    raise ValueError(
                        f"{file}: {path!r} has shape {marker.shape}, expected (T, N, 2) or (T, N, 3)."
                    )
                n = _frames_check(marker, n, file, path)
                ep[f"marker/{s}"] = marker.astype(np.float32)
        parts = []
        for path in p.state:
            arr = _read(h5, file, path, "(T, D) state array").astype(np.float32)
            arr = arr.reshape(arr.shape[0], -1) if arr.ndim > 1 else arr[:, None]
            n = _frames_check(arr, n, file, path)
            parts.append(arr)
        if not parts:
            raise ValueError("`--paths.state` is empty: name at least one HDF5 array for observation.state.")
        ep["state"] = np.concatenate(parts, axis=1)
        ep["state_widths"] = [a.shape[1] for a in parts]
        if opts.action_source == NEXT_JOINT:
            joint = _read(h5, file, p.joint, "(T, J) joint positions").astype(np.float32)
            joint = joint.reshape(joint.shape[0], -1)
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
    ep["contact"] = np.stack(
        [ep[f"press/{s}"] > opts.contact_depth_threshold for s in p.sensors], axis=1
    ).astype(np.float32)
    return ep


def episode_task(ep: dict[str, Any], opts: UniVTACImportOptions) -> str:
    """The task string: the flag, else a root attribute of the file, else its folder's name."""
    if opts.task:
        return opts.task
    for name in TASK_ATTRIBUTES:
        value = ep["attrs"].get(name)
        if isinstance(value, str) and value.strip():
            return value.strip()
    return ep["file"].parent.name.replace("_", " ")


def episode_fps(ep: dict[str, Any], opts: UniVTACImportOptions) -> int:
    if opts.fps is not None:
        return opts.fps
    for name in FPS_ATTRIBUTES:
        if name in ep["attrs"]:
            return int(round(float(ep["attrs"][name])))
    return DEFAULT_FPS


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
    # Per episode, the sensors in contact at frame 0.
    contact_at_start: list[list[str]] = field(default_factory=list)
    # Per sensor: the (episode, frame, press depth) with the smallest press depth (the reference candidate).
    least_pressed: dict[str, dict] = field(default_factory=dict)
    # Per sensor: the written no-contact reference image (None when no frame was unpressed).
    reference_images: dict[str, str | None] = field(default_factory=dict)
    fps: int = DEFAULT_FPS

    def tasks_starting_in_contact(self) -> dict[str, int]:
        """Task -> number of its episodes that start in contact (on any sensor)."""
        out: dict[str, int] = {}
        for task, sensors in zip(self.tasks, self.contact_at_start, strict=True):
            if sensors:
                out[task] = out.get(task, 0) + 1
        return out


def import_univtac(
    opts: UniVTACImportOptions,
    repo_id: str,
    root: Path,
    video: bool = False,
    image_writer_threads: int = 4,
    overwrite: bool = False,
) -> ImportSummary:
    """Convert the episode files to a LeRobotDataset v3 at ``root``; returns what it found."""
    files = find_episode_files(opts.input)
    if opts.contact_depth_threshold < 0:
        raise ValueError(f"`--contact_depth_threshold={opts.contact_depth_threshold}` must be >= 0.")
    if root.exists():
        if not overwrite:
            raise FileExistsError(
                f"{root} already exists: choose another --dataset.root, or pass --overwrite=true to replace it."
            )
        shutil.rmtree(root)
    try:
        return _import(opts, files, repo_id, root, video, image_writer_threads)
    except BaseException:
        # A half-written dataset would make the re-run refuse the root: remove what this run created.
        shutil.rmtree(root, ignore_errors=True)
        raise


def _import(
    opts: UniVTACImportOptions,
    files: list[Path],
    repo_id: str,
    root: Path,
    video: bool,
    image_writer_threads: int,
) -> ImportSummary:
    import cv2
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    summary = ImportSummary()
    ds = None
    features: dict[str, dict] = {}
    best: dict[str, tuple[float, np.ndarray]] = {}
    for e, file in enumerate(tqdm(files, desc="importing UniVTAC episodes", unit="ep")):
        ep = read_episode(file, opts)
        task = episode_task(ep, opts)
        if ds is None:
            summary.fps = episode_fps(ep, opts)
            features = dataset_features(ep, opts, video)
            ds = LeRobotDataset.create(
                repo_id=repo_id,
                fps=summary.fps,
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
        summary.contact_at_start.append(
            [s for i, s in enumerate(opts.paths.sensors) if ep["contact"][0, i] > 0.5]
        )
        for s in opts.paths.sensors:
            press = ep[f"press/{s}"]
            t = int(np.argmin(press))
            if s not in best or press[t] < best[s][0]:
                best[s] = (float(press[t]), ep[f"rgb/{s}"][t].copy())
                summary.least_pressed[s] = {"episode": e, "frame": t, "press_depth": float(press[t])}
    ds.finalize()
    ref_dir = root / "meta" / "tactile_reference"
    for s in opts.paths.sensors:
        depth, image = best[s]
        limit = (
            opts.contact_depth_threshold
            if opts.reference_max_press_depth is None
            else opts.reference_max_press_depth
        )
        if depth <= limit:
            ref_dir.mkdir(parents=True, exist_ok=True)
            path = ref_dir / f"tactile_{s}.png"
            cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            summary.reference_images[s] = str(path)
        else:
            summary.reference_images[s] = None
    record = {"settings": asdict(opts), "summary": asdict(summary), "video": video, "repo_id": repo_id}
    (root / IMPORT_RECORD).write_text(json.dumps(record, indent=2, sort_keys=True))
    return summary


def start_in_contact_report(summary: ImportSummary, sensors: list[str]) -> str:
    """What to print about the reference: which tasks start in contact and what to train them with."""
    lines = []
    starting = summary.tasks_starting_in_contact()
    refs = [summary.reference_images.get(s) for s in sensors]
    ref_flag = (
        f"--policy.reference_images='[{','.join(refs)}]'"
        if all(refs)
        else "--policy.reference_images='[...]'"
    )
    for task in dict.fromkeys(summary.tasks):
        n = summary.tasks.count(task)
        if task in starting:
            lines.append(
                f"task {task!r}: {starting[task]} of {n} episodes start in contact (press depth > threshold at "
                "frame 0): this task starts in contact: train with `--policy.reference_mode=image` and a "
                f"no-contact image ({ref_flag}), or `key`; the default first_frame reference is wrong here."
            )
        else:
            lines.append(f"task {task!r}: no episode starts in contact; the first_frame reference works.")
    for s in sensors:
        lp = summary.least_pressed[s]
        if summary.reference_images.get(s):
            lines.append(
                f"no-contact reference for tactile_{s}: {summary.reference_images[s]} (episode {lp['episode']}, "
                f"frame {lp['frame']}, press depth {lp['press_depth']:g})."
            )
        else:
            lines.append(
                f"no unpressed frame for tactile_{s} (least press depth {lp['press_depth']:g}, episode "
                f"{lp['episode']} frame {lp['frame']}): no reference image written; record one with the sensor "
                "untouched for reference_mode=image."
            )
    return "\n".join(lines)
