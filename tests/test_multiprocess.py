"""Several processes: ``torchrun --nproc-per-node=2 lerobot-train`` (LeRobot's accelerate/DDP path, CPU and
loopback only) trains every backbone, and both ranks end with identical parameters and buffers.

CI runs ``fusion=caat`` for each backbone (the mode with every CAAT module in the graph: detector, scaling,
per-modality readout). ``CAAT_TEST_ALL_FUSION_MODES=1`` runs concat and gate too (9 runs, a few minutes).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import subprocess
import time
import warnings
from pathlib import Path

import psutil
import pytest
from caat_test_utils import BIN, TINY_ACT, TINY_CAAT, TINY_DIFFUSION
from safetensors.torch import load_file

from lerobot_caat.cli_args import cli_flags

ROOT = Path(__file__).resolve().parents[1]
FUSIONS = ["caat", "concat", "gate"] if os.environ.get("CAAT_TEST_ALL_FUSION_MODES") else ["caat"]


def _backbone_flags(backbone: str, tokenizer: Path) -> list[str]:
    if backbone == "caat_act":
        return cli_flags("policy", {**TINY_ACT, **TINY_CAAT})
    if backbone == "caat_diffusion":
        return [*cli_flags("policy", {**TINY_DIFFUSION, **TINY_CAAT}), "--dataset.use_imagenet_stats=false"]
    from caat_pi0_test_utils import tiny_cli_args

    return tiny_cli_args(tokenizer)


class RunTimedOutError(Exception):
    """A command did not finish in time; every process it started has been killed."""


def _run_process_group(cmd: list[str], env: dict[str, str], timeout: int) -> subprocess.CompletedProcess:
    """``subprocess.run(cmd)`` that, on timeout, kills every process the command started (its own group and
    each descendant that left it, such as torchrun's ranks), so none outlives the test, and raises
    :class:`RunTimedOutError` with the output so far."""
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        # Descendants first, found by parent links whatever session they moved to (torchrun starts each rank
        # with start_new_session=True, out of reach of its group): once their parent dies they are re-parented.
        for child in psutil.Process(proc.pid).children(recursive=True):
            with contextlib.suppress(psutil.NoSuchProcess):
                child.kill()
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=60)
        raise RunTimedOutError(
            f"{cmd[0]} did not finish in {timeout} s; its output:\n{(out + err)[-6000:]}"
        ) from None
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def _torchrun(
    args: list[str], env: dict[str, str], tmp_path: Path
) -> tuple[subprocess.CompletedProcess, Path, Path]:
    """``torchrun --standalone --nproc-per-node=2 tests/instrumented_cli.py lerobot-train <args>`` with a
    parameter dump per rank; returns the run, its output dir and its dump dir.

    One timeout is run again, in fresh folders: torch's gloo process group can deadlock in its destructor
    when a rank exits (the destructor holds the GIL while it waits for the group's worker thread, which
    needs the GIL to free a finished barrier's tensors: pytorch/pytorch#56297, open), and lerobot-train
    ends with a barrier right before it tears the group down. Seen once here (2026-12-23, the suite beside
    a training run): rank 0 had finished, rank 1 hung in ``~ProcessGroupGloo`` after training. A second
    timeout fails the test."""
    for attempt in (1, 2):
        out, dumps = tmp_path / f"ddp{attempt}", tmp_path / f"ranks{attempt}"
        cmd = [
            str(BIN / "torchrun"),
            "--standalone",
            "--nproc-per-node=2",
            str(
                ROOT / "tests" / "instrumented_cli.py"
            ),  # the real lerobot-train, + a parameter dump per rank
            "lerobot-train",
            *args,
            f"--output_dir={out}",
        ]
        try:
            return _run_process_group(cmd, {**env, "PARAM_DUMP_DIR": str(dumps)}, timeout=300), out, dumps
        except RunTimedOutError as timed_out:
            if attempt == 2:
                pytest.fail(str(timed_out))
            warnings.warn(f"first torchrun attempt timed out, running it again: {timed_out}", stacklevel=2)
    raise AssertionError("unreachable")


@pytest.mark.parametrize("fusion", FUSIONS)
@pytest.mark.parametrize("backbone", ["caat_act", "caat_diffusion", "caat_pi0"])
def test_torchrun_two_processes_end_with_identical_parameters(
    backbone, fusion, tactile_dataset, tokenizer, tmp_path
):
    if backbone == "caat_pi0":
        pytest.importorskip("transformers")
    repo_id, root = tactile_dataset
    proc, out, dumps = _torchrun(
        [
            f"--policy.type={backbone}",
            f"--policy.fusion={fusion}",
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={root}",
            "--steps=2",
            "--batch_size=2",
            "--save_freq=2",
            "--log_freq=1",
            "--num_workers=0",
            "--wandb.enable=false",
            *_backbone_flags(backbone, tokenizer),
        ],
        {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"},
        tmp_path,
    )
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-6000:]
    assert "Effective batch size: 2 x 2 = 4" in log, log[-3000:]
    rank0, rank1 = (json.loads((dumps / f"rank{r}.json").read_text()) for r in (0, 1))
    assert rank0 == rank1, sorted(k for k in rank0 if rank0[k] != rank1.get(k))[:10]
    # The ranks hold what rank 0 saved at the last step: the dump is of the trained policy.
    saved = load_file(out / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors")
    assert saved and set(saved) <= set(rank0)
    for name, tensor in saved.items():
        assert hashlib.sha256(tensor.contiguous().numpy().tobytes()).hexdigest() == rank0[name], name


def _running(stat: Path) -> bool:
    try:
        return stat.read_text().rsplit(")", 1)[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_a_timed_out_run_leaves_no_process_it_started(tmp_path):
    """The helper above kills every process the command started: a child in the command's process group and
    one that moved to a session of its own (as torchrun's ranks do), both holding the output pipes open."""
    import sys

    grouped, detached = tmp_path / "grouped.pid", tmp_path / "detached.pid"
    leave_session = (
        f"import os, time; os.setsid(); open({str(detached)!r}, 'w').write(str(os.getpid())); time.sleep(60)"
    )
    script = f"sleep 60 & echo $! > {grouped}; {sys.executable} -c {leave_session!r} & wait"
    start = time.monotonic()
    with pytest.raises(RunTimedOutError, match="did not finish in 2 s"):
        _run_process_group(["bash", "-c", script], env=dict(os.environ), timeout=2)
    assert time.monotonic() - start < 30  # the detached child held the pipes: it was killed, not waited for
    for pid_file in (grouped, detached):
        child = Path(f"/proc/{int(pid_file.read_text())}/stat")
        # Gone, or a zombie waiting for init to reap it (state field "Z"): no longer running either way.
        deadline = time.monotonic() + 5
        while _running(child):
            assert time.monotonic() < deadline, f"the timed-out run's child {pid_file.stem} is still running"
            time.sleep(0.05)
