"""Dynamic Tactile Masking (paper Sec. 3.2): zero tactile tokens that look like the no-contact reference."""

from __future__ import annotations

import torch.nn.functional as F  # noqa: N812
from torch import Tensor


def token_similarity(tokens: Tensor, reference_tokens: Tensor, eps: float = 1e-8) -> Tensor:
    """Cosine similarity c_{t,n} between each token and the reference token at the same position.

    Args:
        tokens, reference_tokens: (..., N, D) encoder features.
    Returns:
        (..., N) similarities in [-1, 1].
    """
    return F.cosine_similarity(tokens, reference_tokens.expand_as(tokens), dim=-1, eps=eps)


def dynamic_tactile_mask(tokens: Tensor, reference_tokens: Tensor, threshold: float) -> tuple[Tensor, Tensor]:
    """M_{t,n} = 1[c_{t,n} < rho]: True for contact-relevant tokens, False for unchanged background.

    Returns:
        keep: (..., N) bool mask, similarity: (..., N).
    """
    similarity = token_similarity(tokens, reference_tokens)
    return similarity < threshold, similarity
