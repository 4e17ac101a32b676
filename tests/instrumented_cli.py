"""Run a LeRobot console script in this process, instrumented at two boundaries the tests cannot reach.

    python tests/instrumented_cli.py lerobot-train --policy.type=caat_act ...    # also under torchrun

- ``FAKE_HUB_CACHE=<dir>``: the Hugging Face Hub client is patched where it leaves the machine
  (``HfApi.create_repo``, ``HfApi.upload_folder``, ``RepoCard.validate``; the Hub is unreachable here).
  Uploads land in ``<dir>`` in the Hub cache layout (``models--<user>--<name>/refs/main`` and
  ``snapshots/<commit>/``), so a later ``HF_HUB_CACHE=<dir> HF_HUB_OFFLINE=1 lerobot-eval
  --policy.path=<user>/<name>`` loads exactly what was uploaded; each upload's file list is appended to
  ``<dir>/uploads.jsonl``.
- ``PARAM_DUMP_DIR=<dir>``: when ``lerobot-train`` reaches ``accelerator.end_training()`` (after its last
  barrier, before the process group is torn down), every process writes the sha256 of each tensor of its
  policy's state dict to ``<dir>/rank<RANK>.json`` (distributed runs keep a full replica per rank). Written
  before the teardown, so a caller can tell a finished run whose teardown hangs (pytorch/pytorch#56297) from
  one that never finished.
- ``SIGKILL_AFTER_CHECKPOINT=<n>``: ``lerobot-train`` kills itself with SIGKILL right after it points
  ``checkpoints/last`` at its n-th checkpoint: a crash at a known step, whatever the machine's load (a kill
  from outside races the run's next steps).
- ``SIGINT_IN_EPISODE=<n>``: ``lerobot-record`` sends itself SIGINT (a user's Ctrl-C) once it has saved n
  episodes and added 5 frames to the next: an interruption mid-episode whatever the machine's load (a signal
  from outside, timed by polling the log, can miss a short episode).
- ``ACT_CALLS_LOG=<file>``: each ``CAATACTPolicy.select_action`` (one per control step) and each
  ``predict_action_chunk`` (one per planned chunk) appends its name and the policy's ``n_action_steps`` and
  ``temporal_ensemble_coeff`` to ``<file>``: what the policy a deployment CLI built actually does per step.

Everything else is the real console script's ``main``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from importlib.metadata import entry_points
from pathlib import Path


def _patch_hub(cache: Path) -> None:
    from huggingface_hub import HfApi, RepoCard
    from huggingface_hub.hf_api import CommitInfo, RepoUrl
    from huggingface_hub.utils import filter_repo_objects

    def create_repo(self, repo_id: str, *args, **kwargs) -> RepoUrl:
        return RepoUrl(f"https://huggingface.co/{repo_id}")

    def upload_folder(
        self, *, repo_id: str, folder_path, allow_patterns=None, ignore_patterns=None, **kwargs
    ):
        repo = cache / f"models--{repo_id.replace('/', '--')}"
        ref = repo / "refs" / "main"
        # One evolving snapshot: LeRobot pushes model, preprocessor and postprocessor as three commits.
        commit = ref.read_text() if ref.exists() else hashlib.sha1(repo_id.encode()).hexdigest()
        snapshot = repo / "snapshots" / commit
        folder = Path(folder_path)
        names = [str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()]
        kept = list(
            filter_repo_objects(names, allow_patterns=allow_patterns, ignore_patterns=ignore_patterns)
        )
        for name in kept:
            (snapshot / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(folder / name, snapshot / name)
        ref.parent.mkdir(parents=True, exist_ok=True)
        ref.write_text(commit)
        with (cache / "uploads.jsonl").open("a") as f:
            f.write(json.dumps({"repo_id": repo_id, "files": sorted(kept)}) + "\n")
        url = f"https://huggingface.co/{repo_id}/commit/{commit}"
        return CommitInfo(
            commit_url=url,
            commit_message=kwargs.get("commit_message") or "",
            commit_description="",
            oid=commit,
        )

    HfApi.create_repo = create_repo
    HfApi.upload_folder = upload_folder
    RepoCard.validate = lambda self, repo_type=None: None  # posts the card to the Hub's validator


def _dump_parameters_at_end_training(folder: Path) -> None:
    """Capture the policy ``lerobot-train`` builds; write its parameter hashes when it calls ``end_training``."""
    import lerobot.scripts.lerobot_train as train_script
    from accelerate import Accelerator

    built = []
    make_policy = train_script.make_policy

    def capture(*args, **kwargs):
        built.append(make_policy(*args, **kwargs))
        return built[-1]

    train_script.make_policy = capture
    end_training = Accelerator.end_training

    def dump_then_end_training(self) -> None:
        hashes = {  # parameters and persistent buffers, by the names the checkpoint uses
            name: hashlib.sha256(t.detach().cpu().contiguous().numpy().tobytes()).hexdigest()
            for name, t in built[-1].state_dict().items()
        }
        folder.mkdir(parents=True, exist_ok=True)
        rank = os.environ.get("RANK", "0")
        partial = folder / f".rank{rank}.json.partial"  # renamed whole: a reader never sees half a file
        partial.write_text(json.dumps(hashes, indent=1))
        partial.rename(folder / f"rank{rank}.json")
        end_training(self)

    Accelerator.end_training = dump_then_end_training


def _sigkill_after_checkpoint(n: int) -> None:
    import signal

    import lerobot.scripts.lerobot_train as train_script

    update_last_checkpoint = train_script.update_last_checkpoint
    saved = []

    def update_then_maybe_die(checkpoint_dir):
        result = update_last_checkpoint(checkpoint_dir)
        saved.append(checkpoint_dir)
        if len(saved) == n:
            sys.stdout.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        return result

    train_script.update_last_checkpoint = update_then_maybe_die


def _sigint_in_episode(n: int) -> None:
    import signal

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    add_frame = LeRobotDataset.add_frame
    sent = []

    def add_then_maybe_interrupt(self, frame) -> None:
        add_frame(self, frame)
        if not sent and self.meta.total_episodes == n and self.writer.episode_buffer["size"] >= 5:
            sent.append(True)
            os.kill(os.getpid(), signal.SIGINT)  # raises KeyboardInterrupt here, in the record loop

    LeRobotDataset.add_frame = add_then_maybe_interrupt
    # Ctrl-C raises KeyboardInterrupt as in a terminal, also when this process was started with SIGINT
    # ignored (a background job of a non-interactive shell, e.g. a suite run under nohup, inherits SIG_IGN,
    # and Python then installs no handler).
    signal.signal(signal.SIGINT, signal.default_int_handler)


def _log_act_calls(log: Path) -> None:
    from lerobot_caat.policies.caat_act.modeling_caat_act import CAATACTPolicy

    def logged(name: str):
        method = getattr(CAATACTPolicy, name)

        def call(self, *args, **kwargs):
            record = {
                "call": name,
                "n_action_steps": self.config.n_action_steps,
                "temporal_ensemble_coeff": self.config.temporal_ensemble_coeff,
            }
            with log.open("a") as f:
                f.write(json.dumps(record) + "\n")
            return method(self, *args, **kwargs)

        return call

    for name in ("select_action", "predict_action_chunk"):
        setattr(CAATACTPolicy, name, logged(name))


def main() -> None:
    name, sys.argv = sys.argv[1], [sys.argv[1], *sys.argv[2:]]
    if cache := os.environ.get("FAKE_HUB_CACHE"):
        _patch_hub(Path(cache))
    if folder := os.environ.get("PARAM_DUMP_DIR"):
        _dump_parameters_at_end_training(Path(folder))
    if n := os.environ.get("SIGKILL_AFTER_CHECKPOINT"):
        _sigkill_after_checkpoint(int(n))
    if n := os.environ.get("SIGINT_IN_EPISODE"):
        _sigint_in_episode(int(n))
    if log := os.environ.get("ACT_CALLS_LOG"):
        _log_act_calls(Path(log))
    (script,) = [e for e in entry_points(group="console_scripts") if e.name == name]
    script.load()()


if __name__ == "__main__":
    main()
