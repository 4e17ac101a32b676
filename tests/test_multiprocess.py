"""Several processes: ``torchrun --nproc-per-node=2 lerobot-train`` (LeRobot's accelerate/DDP path, CPU and
loopback only) trains every backbone, and both ranks end with identical parameters and buffers.

CI runs ``fusion=caat`` for each backbone (the mode with every CAAT module in the graph: detector, scaling,
per-modality readout). ``CAAT_TEST_ALL_FUSION_MODES=1`` runs concat and gate too (9 runs, a few minutes).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import time
from pathlib import Path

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


def _run_process_group(cmd: list[str], env: dict[str, str], timeout: int) -> subprocess.CompletedProcess:
    """``subprocess.run(cmd)`` in a session of its own: on timeout the whole group (torchrun and every rank it
    started) is killed, so no rank outlives the test, and the test fails with the output so far."""
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"{cmd[0]} did not finish in {timeout} s; its output:\n{(out + err)[-6000:]}")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


@pytest.mark.parametrize("fusion", FUSIONS)
@pytest.mark.parametrize("backbone", ["caat_act", "caat_diffusion", "caat_pi0"])
def test_torchrun_two_processes_end_with_identical_parameters(
    backbone, fusion, tactile_dataset, tokenizer, tmp_path
):
    if backbone == "caat_pi0":
        pytest.importorskip("transformers")
    repo_id, root = tactile_dataset
    out, dumps = tmp_path / "ddp", tmp_path / "ranks"
    proc = _run_process_group(
        [
            str(BIN / "torchrun"),
            "--standalone",
            "--nproc-per-node=2",
            str(
                ROOT / "tests" / "instrumented_cli.py"
            ),  # the real lerobot-train, + a parameter dump per rank
            "lerobot-train",
            f"--policy.type={backbone}",
            f"--policy.fusion={fusion}",
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={root}",
            f"--output_dir={out}",
            "--steps=2",
            "--batch_size=2",
            "--save_freq=2",
            "--log_freq=1",
            "--num_workers=0",
            "--wandb.enable=false",
            *_backbone_flags(backbone, tokenizer),
        ],
        env={**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PARAM_DUMP_DIR": str(dumps)},
        timeout=600,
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


def test_a_timed_out_run_leaves_no_process_of_its_group(tmp_path):
    """The helper above kills the children too (torchrun's ranks), not only the process it started."""
    pid_file = tmp_path / "child.pid"
    with pytest.raises(pytest.fail.Exception, match="did not finish in 2 s"):
        _run_process_group(
            ["bash", "-c", f"sleep 60 & echo $! > {pid_file}; wait"], env=dict(os.environ), timeout=2
        )
    child = Path(f"/proc/{int(pid_file.read_text())}/stat")
    # Gone, or a zombie waiting for init to reap it (state field "Z"): no longer running either way.
    deadline = time.monotonic() + 5
    while _running(child):
        assert time.monotonic() < deadline, "the timed-out run's child process is still running"
        time.sleep(0.05)
