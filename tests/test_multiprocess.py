"""Several processes: ``torchrun --nproc-per-node=2 lerobot-train`` (LeRobot's accelerate/DDP path, CPU and
loopback only) trains every backbone, and both ranks end with identical parameters and buffers.

CI runs ``fusion=caat`` for each backbone (the mode with every CAAT module in the graph: detector, scaling,
per-modality readout). ``CAAT_TEST_ALL_FUSION_MODES=1`` runs concat and gate too (9 runs, a few minutes).
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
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


@pytest.mark.parametrize("fusion", FUSIONS)
@pytest.mark.parametrize("backbone", ["caat_act", "caat_diffusion", "caat_pi0"])
def test_torchrun_two_processes_end_with_identical_parameters(
    backbone, fusion, tactile_dataset, tokenizer, tmp_path
):
    if backbone == "caat_pi0":
        pytest.importorskip("transformers")
    repo_id, root = tactile_dataset
    out, dumps = tmp_path / "ddp", tmp_path / "ranks"
    proc = subprocess.run(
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
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PARAM_DUMP_DIR": str(dumps)},
        check=False,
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
