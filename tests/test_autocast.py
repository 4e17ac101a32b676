"""bf16 autocast, as ``lerobot-train`` / ``lerobot-eval`` enable it from ``policy.dtype`` / ``use_amp``
(through Accelerate): the tactile path (packing, real-row encoder, length groups, partitioned readout) keeps
its dtypes consistent. Run on CPU autocast here; on GPU it is the same dispatch with CUDA kernels."""

from __future__ import annotations

import pytest
import torch
from test_caat_act import make_batch as act_batch
from test_caat_act import make_policy as act_policy
from test_token_packing import _touch


def _train_and_predict(policy, batch: dict) -> None:
    policy.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _ = policy.forward(dict(batch))
    loss.backward()
    assert torch.isfinite(loss)
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in policy.parameters())
    policy.eval()
    policy.reset()
    obs = {k: v for k, v in batch.items() if not k.startswith("action")}
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        actions = policy.predict_action_chunk(obs)
    assert torch.isfinite(actions.float()).all()


@pytest.mark.parametrize("fusion", ["caat", "concat", "gate"])
def test_caat_act_trains_and_predicts_under_bf16_autocast(fusion):
    policy = act_policy(fusion=fusion, reference_mode="key", reference_keys=["ref_l", "ref_r"])
    _train_and_predict(policy, _touch(act_batch(3, references=True), "-qa"))  # packed, with padding


@pytest.mark.parametrize("fusion", ["caat", "concat"])
def test_caat_diffusion_trains_and_predicts_under_bf16_autocast(fusion):
    from caat_diffusion_test_utils import model_batch, tiny_config

    from lerobot_caat.policies.caat_diffusion.modeling_caat_diffusion import CAATDiffusionPolicy

    config = tiny_config(
        fusion=fusion, num_train_timesteps=4, reference_mode="key", reference_keys=["ref_l", "ref_r"]
    )
    _train_and_predict(CAATDiffusionPolicy(config), _touch(model_batch(3), "-qa", history=True))
